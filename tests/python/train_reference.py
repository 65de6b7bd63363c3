#!/usr/bin/env python3
"""The SOGM 3D-2D network in PyTorch, timed on samples that `sogm bench train` exported.

The architecture, loss and optimiser are written to match sogm's (src/model, src/train) layer
for layer: a rigid KPConv back-end (KP-FCNN encoder of strided and bottleneck blocks, nearest
upsampling decoder with skips, 4-class head), the max-pool projection to the SOGM grid, the 2D
U-Net, the t = 0 and merged heads, one propagation block per future step with its own head; 3D
cross-entropy, BCE on the initial maps and the Active-Mask BCE on the future steps; SGD with
momentum, weight decay and clipping by value. It is the comparison that issue 6 asks for: the
same network, batch and thread count, so that sogm's training speed can be read as a ratio.

Usage: python3 tests/python/train_reference.py DIR  (DIR holds manifest.json and sample_*.bin)
Prints one JSON object: train_samples_per_s, infer_ms_per_sample, losses, threads, torch.
"""

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

SLOPE = 0.1


def leaky(x):
    return F.leaky_relu(x, SLOPE)


def pad(x):
    return torch.cat([x, x.new_zeros((1, x.shape[1]))], 0)


def max_pool(x, idx, nq, k):
    return pad(x)[idx].view(nq, k, x.shape[1]).max(1).values


class PointBn(nn.Module):
    def __init__(self, c, m):
        super().__init__()
        self.bn = nn.BatchNorm1d(c, momentum=m)

    def forward(self, x):  # [N, C]
        return self.bn(x)


class Unary(nn.Module):
    def __init__(self, cin, cout, relu, m):
        super().__init__()
        self.lin = nn.Linear(cin, cout, bias=False)
        self.bn = PointBn(cout, m)
        self.relu = relu

    def forward(self, x):
        y = self.bn(self.lin(x))
        return leaky(y) if self.relu else y


class KpConv(nn.Module):
    """Sum over neighbours and kernel points of max(0, 1 - |p - kp| / sigma) W_kp x."""

    def __init__(self, cin, cout, radius, sigma, kernel_unit):
        super().__init__()
        self.register_buffer("kernel", torch.tensor(kernel_unit, dtype=torch.float32) * radius)
        self.nk = self.kernel.shape[0]
        self.cin = cin
        self.sigma = sigma
        self.weights = nn.Linear(self.nk * cin, cout, bias=False)

    def forward(self, q, s, x, nb, k):
        nq = q.shape[0]
        rel = s[nb].view(nq, k, 3) - q.view(nq, 1, 3)
        d = (rel.view(nq, k, 1, 3) - self.kernel.view(1, 1, self.nk, 3)).pow(2).sum(3).sqrt()
        w = (1.0 - d / self.sigma).clamp_min(0.0)  # [nq, k, nk]
        f = x[nb].view(nq, k, self.cin)
        wf = torch.bmm(w.transpose(1, 2), f).reshape(nq, self.nk * self.cin)
        return self.weights(wf)


class Resnetb(nn.Module):
    def __init__(self, cin, cout, dl, strided, m, kernel, radius, extent):
        super().__init__()
        mid = max(cout // 4, 1)
        self.u1 = Unary(cin, mid, True, m)
        self.conv = KpConv(mid, mid, radius * dl, extent * dl, kernel)
        self.bn = PointBn(mid, m)
        self.u2 = Unary(mid, cout, False, m)
        self.shortcut = Unary(cin, cout, False, m) if cin != cout else None
        self.strided = strided

    def forward(self, x, lv, nxt):
        y = self.u1(x)
        if self.strided:
            q, nq, idx, k = nxt["pts"][: nxt["n"]], nxt["n"], lv["pools"], lv["pool_k"]
        else:
            q, nq, idx, k = lv["pts"][: lv["n"]], lv["n"], lv["nb"], lv["k"]
        y = self.conv(q, lv["pts"], pad(y), idx, k)
        y = self.u2(leaky(self.bn(y)))
        s = max_pool(x, idx, nq, k) if self.strided else x
        if self.shortcut is not None:
            s = self.shortcut(s)
        return leaky(y + s)


class Kpfcnn(nn.Module):
    def __init__(self, width, levels, first_dl, m, kernel, radius, extent):
        super().__init__()
        w = lambda l: width << l
        half = max(width // 2, 1)
        dl = lambda l: first_dl * (1 << l)
        self.strided = nn.ModuleList(
            Resnetb(half if l == 1 else w(l - 1), w(l - 1), dl(l - 1), True, m, kernel, radius, extent)
            for l in range(1, levels)
        )
        self.blocks = nn.ModuleList(
            Resnetb(w(l - 1), w(l), dl(l), False, m, kernel, radius, extent) for l in range(1, levels)
        )
        skip = lambda l: half if l == 0 else w(l)
        self.decoder = nn.ModuleList(
            Unary(w(l) + skip(l - 1), width if l == 1 else w(l - 1), True, m)
            for l in reversed(range(1, levels))
        )
        self.simple = KpConv(3, half, radius * first_dl, extent * first_dl, kernel)
        self.simple_bn = PointBn(half, m)
        self.head = Unary(width, width, True, m)
        self.head_out = nn.Linear(width, 4)

    def forward(self, c):
        lv = c["levels"]
        l0 = lv[0]
        x = leaky(self.simple_bn(self.simple(l0["pts"][: l0["n"]], l0["pts"], pad(c["features"]), l0["nb"], l0["k"])))
        skips = [x]
        for l in range(1, len(lv)):
            x = self.strided[l - 1](x, lv[l - 1], lv[l])
            x = self.blocks[l - 1](x, lv[l], None)
            skips.append(x)
        x = skips.pop()
        for i, unary in enumerate(self.decoder):
            l = len(lv) - 1 - i
            x = unary(torch.cat([pad(x)[lv[l - 1]["up"]], skips[l - 1]], 1))
        return x, self.head_out(self.head(x))


def project(feats, c):
    g, m = c["grid"], c["max_2d_pools"]
    pooled = max_pool(feats, c["pools_2d"], g * g, m)
    return pooled.t().reshape(1, feats.shape[1], g, g)


class ConvBn(nn.Module):
    def __init__(self, cin, cout, k, stride, m):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride=stride, padding=1 if k == 3 else 0, bias=False)
        self.bn = nn.BatchNorm2d(cout, momentum=m)

    def forward(self, x):
        return self.bn(self.conv(x))


class Resnet2d(nn.Module):
    def __init__(self, cin, cout, stride, m):
        super().__init__()
        mid = max(cout // 4, 1)
        self.a = ConvBn(cin, mid, 1, 1, m)
        self.b = ConvBn(mid, mid, 3, stride, m)
        self.c = ConvBn(mid, cout, 1, 1, m)
        self.shortcut = ConvBn(cin, cout, 1, stride, m) if (cin != cout or stride != 1) else None

    def forward(self, x):
        y = leaky(self.a(x))
        y = leaky(self.b(y))
        y = self.c(y)
        s = self.shortcut(x) if self.shortcut is not None else x
        return leaky(y + s)


class Unet2d(nn.Module):
    def __init__(self, width, levels, resnets, m):
        super().__init__()
        w = lambda l: width << l
        self.down = nn.ModuleList(
            nn.ModuleList(
                Resnet2d(w(l - 1) if (k == 0 and l > 0) else w(l), w(l), 2 if (k == 0 and l > 0) else 1, m)
                for k in range(max(resnets, 1))
            )
            for l in range(levels)
        )
        self.up = nn.ModuleList(ConvBn(w(l + 1) + w(l), w(l), 1, 1, m) for l in range(max(levels - 1, 0)))

    def forward(self, x):
        skips = []
        for blocks in self.down:
            for b in blocks:
                x = b(x)
            skips.append(x)
        x = skips.pop()
        for l in reversed(range(len(self.up))):
            skip = skips[l]
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
            x = leaky(self.up[l](torch.cat([x, skip], 1)))
        return x


class Net2d(nn.Module):
    def __init__(self, cfg, in_channels):
        super().__init__()
        w, m = cfg["width"], cfg["bn_momentum_2d"]
        n_props = 1 if cfg["shared"] else cfg["steps"]
        self.input = ConvBn(in_channels, w, 1, 1, m)
        self.unet = Unet2d(w, cfg["levels"], cfg["resnets"], m)
        self.init_head = nn.Conv2d(w, 3, 1)
        self.merge_head = nn.Conv2d(w, 3, 1)
        self.props = nn.ModuleList(
            nn.ModuleList(Resnet2d(w, w, 1, m) for _ in range(max(cfg["prop_resnets"], 1))) for _ in range(n_props)
        )
        self.heads = nn.ModuleList(nn.Conv2d(w, 3, 1) for _ in range(n_props))

    def forward(self, x, steps):
        x = self.unet(leaky(self.input(x)))
        init, merged = self.init_head(x), self.merge_head(x)
        future = []
        for s in range(steps):
            k = min(s, len(self.props) - 1)
            for b in self.props[k]:
                x = b(x)
            future.append(self.heads[k](x))
        return init, merged, future


class SogmNet(nn.Module):
    def __init__(self, man):
        super().__init__()
        cfg = man["model"]
        self.project_classes = bool(cfg.get("project_classes", False))
        self.back = Kpfcnn(
            cfg["width"], man["pyramid_levels"], man["first_dl"], cfg["bn_momentum"],
            man["kernel_points_unit"], man["conv_radius_cells"], man["kp_extent_cells"],
        )
        self.front = Net2d(cfg, cfg["width"] + (4 if self.project_classes else 0))

    def forward(self, clouds, steps):
        maps, logits = [], []
        for c in clouds:
            feats, lg = self.back(c)
            if self.project_classes:
                feats = torch.cat([feats, torch.softmax(lg, 1)], 1)
            maps.append(project(feats, c))
            logits.append(lg)
        return self.front(torch.cat(maps, 0), steps), logits


def bce_map(x, y):
    return -(F.logsigmoid(x) * y + F.logsigmoid(-x) * (1.0 - y))


def weighted_bce(x, y, dynamic_weight):
    """BCE, dynamic_weight times at occupied cells of the dynamic channel (channel 2)."""
    m = bce_map(x, y)
    if dynamic_weight == 1.0:
        return m
    dyn = torch.zeros(1, y.shape[1], 1, 1)
    dyn[0, 2] = 1.0
    return m * (1.0 + (dynamic_weight - 1.0) * (y > 0.01).float() * dyn)


def masked_bce(x, y, neg_pos_ratio, dynamic_weight):
    b, c, h, w = x.shape
    gt_any = y.sum(1, keepdim=True) > 0.01
    pred = torch.sigmoid(x.detach()).sum(1, keepdim=True) > 0.03
    pos = gt_any | pred
    ratio = pos.float().sum().item() / (b * h * w)
    thresh = 0.0 if ratio >= 0.99 else min(1.0 - ratio * neg_pos_ratio / (1.0 - ratio), 0.99)
    mask = (pos | (torch.rand(b, 1, h, w) > thresh)).float().repeat(1, c, 1, 1)
    return (weighted_bce(x, y, dynamic_weight) * mask).sum() / (mask.sum() + 1e-6)


def loss(net, batch, man):
    clouds = batch["clouds"]
    (init, merged, future), logits = net(clouds, len(batch["future"]))
    ce = 0.0
    for lg, c in zip(logits, clouds):
        picked = torch.log_softmax(lg, 1).gather(1, c["targets"].view(-1, 1)).view(-1)
        m = c["target_mask"]
        ce = ce - (picked * m).sum() / (m.sum() + 1e-6)
    ce = ce / max(len(clouds), 1)
    dw = man.get("dynamic_weight", 1.0)
    init_l = weighted_bce(init, batch["gt0"], dw).mean() + weighted_bce(merged, batch["merged"], dw).mean()
    prop = sum(masked_bce(x, y, man["neg_pos_ratio"], dw) for x, y in zip(future, batch["future"])) / max(len(future), 1)
    total = init_l + man["prop_weight"] * prop
    if man["loss_3d"]:
        total = total + ce
    return total


def load_sample(dir_, entry):
    raw = (Path(dir_) / entry["file"]).read_bytes()
    arrays = {}
    for a in entry["arrays"]:
        dt = np.float32 if a["dtype"] == "f32" else np.int64
        n = int(np.prod(a["shape"]))
        arrays[a["name"]] = (np.frombuffer(raw, dtype=dt, count=n, offset=a["offset"]).reshape(a["shape"]))
    return arrays, entry


def to_tensors(arrays, entry):
    """Tensors for one sample, built from the arrays as the Rust side builds its tensors."""
    t = lambda name: torch.from_numpy(arrays[name].copy())
    levels = []
    for l, lv in enumerate(entry["levels"]):
        d = {"pts": t(f"pts{l}"), "n": lv["n"], "nb": t(f"nb{l}"), "k": lv["k"], "pool_k": lv["pool_k"]}
        if f"pools{l}" in arrays:
            d["pools"] = t(f"pools{l}")
            d["up"] = t(f"up{l}")
        levels.append(d)
    cloud = {
        "levels": levels,
        "features": t("features"),
        "targets": t("targets"),
        "target_mask": t("target_mask"),
        "pools_2d": t("pools_2d"),
        "grid": entry["grid"],
        "max_2d_pools": entry["max_2d_pools"],
    }
    return cloud, t("gt0"), t("merged"), t("future")


def make_batch(samples):
    parts = [to_tensors(a, e) for a, e in samples]
    clouds = [p[0] for p in parts]
    fut = torch.stack([p[3] for p in parts], 0)  # [B, S, 3, G, G]
    return {
        "clouds": clouds,
        "gt0": torch.stack([p[1] for p in parts], 0),
        "merged": torch.stack([p[2] for p in parts], 0),
        "future": [fut[:, s] for s in range(fut.shape[1])],
    }


def main():
    dir_ = sys.argv[1]
    man = json.loads((Path(dir_) / "manifest.json").read_text())
    torch.set_num_threads(man["threads"])
    torch.manual_seed(0)
    samples = [load_sample(dir_, e) for e in man["samples"]]
    bsz = man["batch"]
    chunks = [samples[i : i + bsz] for i in range(0, len(samples), bsz)]
    net = SogmNet(man)
    net.train()
    opt = torch.optim.SGD(net.parameters(), lr=man["lr"], momentum=man["momentum"], weight_decay=man["weight_decay"])
    timed, served, losses = 0.0, 0, []
    for i in range(man["steps"] + 2):
        chunk = chunks[i % len(chunks)]
        t0 = time.perf_counter()
        batch = make_batch(chunk)
        opt.zero_grad(set_to_none=True)
        l = loss(net, batch, man)
        l.backward()
        torch.nn.utils.clip_grad_value_(net.parameters(), man["grad_clip_value"])
        opt.step()
        losses.append(float(l.item()))
        if i >= 2:
            timed += time.perf_counter() - t0
            served += len(chunk)
    net.eval()
    steps = man["model"]["steps"]
    inf = []
    with torch.no_grad():
        for i, s in enumerate(samples[:6]):
            t0 = time.perf_counter()
            b = make_batch([s])
            (_, _, future), _ = net(b["clouds"], steps)
            future[-1].numpy()
            if i > 0:
                inf.append((time.perf_counter() - t0) * 1e3)
    print(json.dumps({
        "train_samples_per_s": served / max(timed, 1e-9),
        "infer_ms_per_sample": sum(inf) / max(len(inf), 1),
        "losses": losses,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "parameters": sum(p.numel() for p in net.parameters()),
        # burn's num_params also counts the batch norms' running means and variances.
        "parameters_and_bn_stats": sum(p.numel() for p in net.parameters())
        + sum(2 * m.num_features for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)),
    }))


if __name__ == "__main__":
    main()
