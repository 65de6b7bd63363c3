//! An annotated session as a ROS 2 MCAP that Foxglove, Lichtblick and RViz open without plugins:
//! every labelled frame as a `sensor_msgs/PointCloud2` in the map frame with x, y, z and a
//! `label` field (0 uncertain, 1 ground, 2 permanent, 3 movable, 4 dynamic: the labels of paper
//! section III-A), the SLAM pose of each frame as `/tf` (map -> lidar), and the permanent map
//! as one latched cloud (transient-local QoS in the channel metadata, as rosbag2 records it);
//! and per frame the 2D cache (section III-B) as one `nav_msgs/OccupancyGrid` per class
//! (`/sogm/cache/permanent`, `movable`, `dynamic`: 100 where the cache holds a point of that
//! class), a square of the network's input radius around the lidar at the cache's cell size.
//! With a model, every frame with a full horizon also gets the network's predicted dynamic
//! channel on the SOGM grid (section III-C): `/sogm/prediction/merged` (the maximum over the
//! horizon, as the paper's figures draw it) and one grid per second ahead
//! (`/sogm/prediction/1s`, `2s`, `3s`), probabilities as 0 to 100.

use super::ExportError;
use crate::ros::{builtin, encode};
use crate::warehouse::Warehouse;
use mcap::records::MessageHeader;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

pub const LABELLED_TOPIC: &str = "/sogm/labelled_points";
pub const PERMANENT_TOPIC: &str = "/sogm/permanent_map";
pub const MAP_FRAME: &str = "map";
pub const LIDAR_FRAME: &str = "lidar";
/// The cache's classes (labels 2, 3, 4) and their grid topics.
pub const CACHE_TOPICS: [(i8, &str); 3] = [
    (2, "/sogm/cache/permanent"),
    (3, "/sogm/cache/movable"),
    (4, "/sogm/cache/dynamic"),
];
pub const MERGED_TOPIC: &str = "/sogm/prediction/merged";
/// The risk map of the prediction (`risk::RiskBuilder`), its maximum over the horizon.
pub const RISK_TOPIC: &str = "/sogm/risk";
/// The session's movable points (label 3) over the exported frames, one per 10 cm voxel.
pub const MOVABLE_TOPIC: &str = "/sogm/movable_points";
/// Voxel of the movable cloud (m).
const MOVABLE_VOXEL_M: f32 = 0.1;
/// The people the online tracker foresees at each frame (`track`), as markers.
pub const PEOPLE_TOPIC: &str = "/sogm/tracked_people";

/// Label names by value, for the report.
const LABELS: [&str; 5] = ["uncertain", "ground", "permanent", "movable", "dynamic"];

/// rosbag2's `offered_qos_profiles` of a latched publisher: durability 1 is transient local,
/// which is what makes a viewer keep the message for a late subscriber.
const TRANSIENT_LOCAL: &str = "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n  \
deadline:\n    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    \
nsec: 4294967295\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    \
nsec: 4294967295\n  avoid_ros_namespace_conventions: false\n";

/// What `export_session` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct SessionReport {
    pub session: String,
    pub out: String,
    pub frames: usize,
    pub points: u64,
    pub permanent_points: usize,
    /// Frames with a 2D cache grid (every exported frame once `sogm cache` ran).
    pub grids: usize,
    /// Frames with a predicted SOGM (`--model`; those with a full horizon).
    pub predictions: usize,
    /// Points per label over the exported frames.
    pub labels: BTreeMap<String, u64>,
    pub topics: Vec<String>,
    /// The Foxglove / Lichtblick layout written beside (`export::layout`).
    pub layout: String,
}

/// The pipeline sections an export reads: the frames, grids, risk and tracker settings.
#[derive(Clone, Copy)]
pub struct Settings<'a> {
    pub sogm: &'a crate::sogm::SogmConfig,
    pub risk: &'a crate::risk::RiskConfig,
    pub tracker: &'a crate::track::TrackerConfig,
}

/// What of a session an export holds: a time range after its first frame, and the topics
/// (all when empty).
#[derive(Clone, Copy, Default)]
pub struct Selection<'a> {
    pub from_s: Option<f64>,
    pub to_s: Option<f64>,
    pub topics: &'a [String],
}

/// Writes the labelled frames of `session` whose stamps fall in [first + from_s, first + to_s)
/// to `out` (beside it, then renamed over), on the selected topics.
pub fn export_session(
    wh: &Warehouse,
    session: &str,
    settings: &Settings<'_>,
    out: &Path,
    selection: &Selection<'_>,
    model: Option<&Path>,
) -> Result<SessionReport, ExportError> {
    let Selection {
        from_s,
        to_s,
        topics: only,
    } = *selection;
    let Settings {
        sogm: sc,
        risk,
        tracker,
    } = *settings;
    // With a model the sample source holds the labelled frames and the cache the export also
    // writes: the session is read and deskewed once.
    let mut src = model
        .map(|_| crate::sogm::sample::SampleSource::load(wh, session))
        .transpose()?;
    let read_frames = match src {
        Some(_) => Vec::new(),
        None => crate::session::labelled_frames(wh, session)?,
    };
    let first_stamp = src
        .as_ref()
        .map_or(&read_frames, |s| &s.frames)
        .first()
        .map(|f| f.stamp_ns);
    let Some(first) = first_stamp else {
        return Err(ExportError::Usage(format!(
            "session {session} has no labelled frame: run `sogm annotate` first"
        )));
    };
    let ns = |s: f64| first + (s * 1e9).round() as i64;
    let (lo, hi) = (from_s.map_or(i64::MIN, ns), to_s.map_or(i64::MAX, ns));
    let permanent = crate::annotate::permanent_map(wh)?;
    let predicted = match (model, src.as_mut()) {
        (Some(dir), Some(s)) => predictions(wh, s, sc, dir, risk, (lo, hi))?,
        _ => Predictions::default(),
    };
    let all_topics: Vec<String> = [LABELLED_TOPIC, "/tf", PERMANENT_TOPIC]
        .into_iter()
        .chain(CACHE_TOPICS.iter().map(|(_, t)| *t))
        .map(str::to_string)
        .chain(model.is_some().then(|| MERGED_TOPIC.to_string()))
        .chain(
            predicted
                .seconds
                .iter()
                .map(|(s, _)| format!("/sogm/prediction/{s}s")),
        )
        .chain(model.is_some().then(|| RISK_TOPIC.to_string()))
        .chain([PEOPLE_TOPIC, MOVABLE_TOPIC, "/tf_static"].map(str::to_string))
        .collect();
    if let Some(unknown) = only.iter().find(|t| !all_topics.contains(t)) {
        return Err(ExportError::Usage(format!(
            "--topics {unknown}: this export's topics are {}",
            all_topics.join(", ")
        )));
    }
    let wanted = |t: &str| only.is_empty() || only.iter().any(|x| x == t);
    let read_cache = if src.is_none() && wh.version(crate::warehouse::Table::Frames2d)?.is_some() {
        crate::sogm::read_frames_2d(wh, session)?
    } else {
        Vec::new()
    };
    let (frames, cache) = match &src {
        Some(s) => (&s.frames, &s.frames_2d),
        None => (&read_frames, &read_cache),
    };
    let cache: BTreeMap<i32, &crate::sogm::Frame2d> = cache.iter().map(|f| (f.frame, f)).collect();
    let people = tracked_people(wh, session, frames, tracker, hi)?;

    let write_err = |msg: String| ExportError::Write {
        path: out.display().to_string(),
        msg,
    };
    let tmp = out.with_extension("mcap.partial");
    let file = std::fs::File::create(&tmp).map_err(|e| write_err(e.to_string()))?;
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .library(format!("sogm {}", env!("CARGO_PKG_VERSION")))
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(1)
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(|e| write_err(e.to_string()))?;
    // A topic left out by the selection gets no channel (None) and its messages are skipped.
    let mut channel = |topic: &str, ty: &str, latched: bool| -> Result<Option<u16>, ExportError> {
        if !wanted(topic) {
            return Ok(None);
        }
        let text = builtin::ros2msg_schema(ty)
            .ok_or_else(|| write_err(format!("no built-in definition of {ty}")))?;
        let sid = w
            .add_schema(&ty.replace('/', "/msg/"), "ros2msg", text.as_bytes())
            .map_err(|e| write_err(e.to_string()))?;
        let mut meta = BTreeMap::new();
        if latched {
            meta.insert(
                "offered_qos_profiles".to_string(),
                TRANSIENT_LOCAL.to_string(),
            );
        }
        w.add_channel(sid, topic, "cdr", &meta)
            .map(Some)
            .map_err(|e| write_err(e.to_string()))
    };
    let ch_cloud = channel(LABELLED_TOPIC, "sensor_msgs/PointCloud2", false)?;
    let ch_tf = channel("/tf", "tf2_msgs/TFMessage", false)?;
    let ch_perm = channel(PERMANENT_TOPIC, "sensor_msgs/PointCloud2", true)?;
    let ch_grid: Vec<(i8, Option<u16>)> = CACHE_TOPICS
        .iter()
        .map(|(l, t)| channel(t, "nav_msgs/OccupancyGrid", false).map(|c| (*l, c)))
        .collect::<Result<_, _>>()?;
    let ch_pred: Vec<(Option<usize>, Option<u16>)> = if model.is_some() {
        let mut v = vec![(
            None,
            channel(MERGED_TOPIC, "nav_msgs/OccupancyGrid", false)?,
        )];
        for (sec, layer) in &predicted.seconds {
            let t = format!("/sogm/prediction/{sec}s");
            v.push((Some(*layer), channel(&t, "nav_msgs/OccupancyGrid", false)?));
        }
        v
    } else {
        Vec::new()
    };
    let ch_risk = model
        .map(|_| channel(RISK_TOPIC, "nav_msgs/OccupancyGrid", false))
        .transpose()?
        .flatten();
    let ch_people = channel(PEOPLE_TOPIC, "visualization_msgs/MarkerArray", false)?;
    let ch_movable = channel(MOVABLE_TOPIC, "sensor_msgs/PointCloud2", true)?;
    let ch_static = channel("/tf_static", "tf2_msgs/TFMessage", true)?;
    let statics = static_transforms(wh, session)?;
    let mut seq: BTreeMap<u16, u32> = BTreeMap::new();
    let mut put = |w: &mut mcap::Writer<BufWriter<std::fs::File>>,
                   ch: Option<u16>,
                   t: i64,
                   data: &[u8]|
     -> Result<(), ExportError> {
        let Some(ch) = ch else {
            return Ok(());
        };
        let n = seq.entry(ch).or_insert(0);
        *n += 1;
        let h = MessageHeader {
            channel_id: ch,
            sequence: *n,
            log_time: t.max(0) as u64,
            publish_time: t.max(0) as u64,
        };
        w.write_to_known_channel(&h, data)
            .map_err(|e| write_err(e.to_string()))
    };

    let mut counts = [0u64; LABELS.len()];
    let (mut n_frames, mut n_points, mut wrote_permanent) = (0usize, 0u64, false);
    let (mut n_grids, mut n_predicted) = (0usize, 0usize);
    let in_range = |f: &&crate::session::LabelledFrame| f.stamp_ns >= lo && f.stamp_ns < hi;
    for f in frames.iter().filter(in_range) {
        if !wrote_permanent {
            let all_permanent = vec![encode_label(2); permanent.len()];
            let msg = encode::labelled_cloud(f.stamp_ns, MAP_FRAME, &permanent, &all_permanent);
            put(&mut w, ch_perm, f.stamp_ns, &msg)?;
            // The latched clouds and static transforms go out with the first frame, so a
            // viewer joining at any time gets them (transient-local QoS).
            let movable = movable_points(frames.iter().filter(in_range));
            let labels = vec![encode_label(3); movable.len()];
            let msg = encode::labelled_cloud(f.stamp_ns, MAP_FRAME, &movable, &labels);
            put(&mut w, ch_movable, f.stamp_ns, &msg)?;
            let tfs: Vec<encode::Tf> = statics
                .iter()
                .map(|(parent, child, t, q)| encode::Tf {
                    stamp_ns: f.stamp_ns,
                    parent,
                    child,
                    t: *t,
                    q: *q,
                })
                .collect();
            put(&mut w, ch_static, f.stamp_ns, &encode::tf_message(&tfs))?;
            wrote_permanent = true;
        }
        let labels: Vec<u8> = f.labels.iter().map(|&l| encode_label(l)).collect();
        for &l in &labels {
            if let Some(c) = counts.get_mut(usize::from(l)) {
                *c += 1;
            }
        }
        let cloud = encode::labelled_cloud(f.stamp_ns, MAP_FRAME, &f.pts, &labels);
        put(&mut w, ch_cloud, f.stamp_ns, &cloud)?;
        let t = f.pose.translation.vector;
        let q = f.pose.rotation.coords;
        let tf = encode::tf_message(&[encode::Tf {
            stamp_ns: f.stamp_ns,
            parent: MAP_FRAME,
            child: LIDAR_FRAME,
            t: [t.x, t.y, t.z],
            q: [q.x, q.y, q.z, q.w],
        }]);
        put(&mut w, ch_tf, f.stamp_ns, &tf)?;
        if let Some(p) = people.get(&f.frame) {
            put(&mut w, ch_people, f.stamp_ns, &people_markers(f, p))?;
        }
        if let Some(c) = cache.get(&f.frame) {
            for (label, ch) in &ch_grid {
                let g = class_grid(c, *label, [t.x, t.y], sc);
                put(
                    &mut w,
                    *ch,
                    f.stamp_ns,
                    &encode::occupancy_grid(&g.as_ref(f.stamp_ns)),
                )?;
            }
            n_grids += 1;
        }
        if let Some(p) = predicted.frames.get(&f.frame) {
            for (layer, ch) in &ch_pred {
                let g = predicted.grid(p.0, &p.1, *layer);
                put(
                    &mut w,
                    *ch,
                    f.stamp_ns,
                    &encode::occupancy_grid(&g.as_ref(f.stamp_ns)),
                )?;
            }
            if let (Some(ch), Some(r)) = (ch_risk, predicted.risk.get(&f.frame)) {
                let g = predicted.grid(p.0, std::slice::from_ref(r), Some(0));
                put(
                    &mut w,
                    Some(ch),
                    f.stamp_ns,
                    &encode::occupancy_grid(&g.as_ref(f.stamp_ns)),
                )?;
            }
            n_predicted += 1;
        }
        n_frames += 1;
        n_points += f.pts.len() as u64;
    }
    if n_frames == 0 {
        drop(w);
        let _ = std::fs::remove_file(&tmp);
        return Err(ExportError::Usage(format!(
            "no frame of session {session} in the time range (it has {} frames over {:.1} s)",
            frames.len(),
            frames.last().map_or(0, |f| f.stamp_ns - first) as f64 * 1e-9
        )));
    }
    w.finish().map_err(|e| write_err(e.to_string()))?;
    drop(w);
    std::fs::rename(&tmp, out).map_err(|e| write_err(e.to_string()))?;
    let topics: Vec<String> = all_topics.into_iter().filter(|t| wanted(t)).collect();
    let layout_path = out.with_extension("layout.json");
    let text = serde_json::to_string_pretty(&super::layout::layout(&topics)).unwrap_or_default();
    std::fs::write(&layout_path, text).map_err(|e| ExportError::Write {
        path: layout_path.display().to_string(),
        msg: e.to_string(),
    })?;
    Ok(SessionReport {
        session: session.to_string(),
        out: out.display().to_string(),
        frames: n_frames,
        points: n_points,
        permanent_points: permanent.len(),
        grids: n_grids,
        predictions: n_predicted,
        labels: LABELS
            .iter()
            .zip(counts)
            .map(|(n, c)| (n.to_string(), c))
            .collect(),
        topics,
        layout: layout_path.display().to_string(),
    })
}

/// Every point labelled movable in `frames`, the first of each 10 cm voxel (map frame).
fn movable_points<'a>(
    frames: impl Iterator<Item = &'a crate::session::LabelledFrame>,
) -> Vec<[f32; 3]> {
    let mut seen = std::collections::HashSet::new();
    let mut out = Vec::new();
    for f in frames {
        for (p, l) in f.pts.iter().zip(&f.labels) {
            if *l != crate::geom::label::MOVABLE {
                continue;
            }
            let key = p.map(|v| (v / MOVABLE_VOXEL_M).floor() as i64);
            if seen.insert(key) {
                out.push(*p);
            }
        }
    }
    out
}

/// A static transform as the log recorded it: parent, child, translation, rotation (x y z w).
type StaticTf = (String, String, [f64; 3], [f64; 4]);

/// The session's static transforms (`/tf_static` of the log, the `transforms` rows with
/// `is_static`), the last of each parent-child pair.
fn static_transforms(wh: &Warehouse, session: &str) -> Result<Vec<StaticTf>, ExportError> {
    use crate::warehouse::{Table, column};
    use arrow::array::{Array, BooleanArray, Float64Array, StringArray};
    let t = Table::Transforms;
    if wh.version(t)?.is_none() {
        return Ok(vec![]);
    }
    let mut out: BTreeMap<(String, String), ([f64; 3], [f64; 4])> = BTreeMap::new();
    for b in wh.read_session(t, session, None)? {
        let st = column::<BooleanArray>(t, &b, "is_static")?;
        let parent = column::<StringArray>(t, &b, "parent")?;
        let child = column::<StringArray>(t, &b, "child")?;
        let f = |n: &str| column::<Float64Array>(t, &b, n);
        let (tx, ty, tz) = (f("tx")?, f("ty")?, f("tz")?);
        let (qx, qy, qz, qw) = (f("qx")?, f("qy")?, f("qz")?, f("qw")?);
        for i in (0..b.num_rows()).filter(|&i| st.is_valid(i) && st.value(i)) {
            out.insert(
                (parent.value(i).to_string(), child.value(i).to_string()),
                (
                    [tx.value(i), ty.value(i), tz.value(i)],
                    [qx.value(i), qy.value(i), qz.value(i), qw.value(i)],
                ),
            );
        }
    }
    Ok(out
        .into_iter()
        .map(|((p, c), (t, q))| (p, c, t, q))
        .collect())
}

/// A person the online tracker foresees: track id, filtered position, velocity (m/s).
type Tracked = (u32, [f64; 2], [f64; 2]);

/// The online tracker (`track`, the `constant_velocity` baseline) run over the session's
/// sweeps from its start to `hi`, with the permanent map of the sessions before it: per frame,
/// the people it foresees. Only sweeps up to each frame feed it, as on the robot.
fn tracked_people(
    wh: &Warehouse,
    session: &str,
    frames: &[crate::session::LabelledFrame],
    tc: &crate::track::TrackerConfig,
    hi: i64,
) -> Result<BTreeMap<i32, Vec<Tracked>>, ExportError> {
    let permanent = crate::annotate::permanent_map_before(wh, session)?;
    let mut det = crate::track::Detector::new(tc, &permanent, None);
    let mut tracker = crate::track::Tracker::new(tc, true);
    let mut out = BTreeMap::new();
    for f in frames.iter().filter(|f| f.stamp_ns < hi) {
        let o = f.pose.translation.vector;
        let sensor = [o.x as f32, o.y as f32, o.z as f32];
        tracker.sweep(&mut det, f.stamp_ns as f64 * 1e-9, &f.pts, sensor);
        out.insert(f.frame, tracker.foreseen_tracks());
    }
    Ok(out)
}

/// One frame's markers: a delete-all (the previous frame's people go), then per person a
/// 1.7 m cylinder standing on the floor and an arrow to where it will be in 1 s. The floor is
/// the median height of the frame's ground points (the sensor's minus 0.7 m without any).
fn people_markers(f: &crate::session::LabelledFrame, people: &[Tracked]) -> Vec<u8> {
    let mut ground: Vec<f32> = f
        .pts
        .iter()
        .zip(&f.labels)
        .filter(|(_, l)| **l == crate::geom::label::GROUND)
        .map(|(p, _)| p[2])
        .collect();
    ground.sort_by(f32::total_cmp);
    let floor = ground
        .get(ground.len() / 2)
        .map_or(f.pose.translation.vector.z - 0.7, |z| f64::from(*z));
    let arrows: Vec<[[f64; 3]; 2]> = people
        .iter()
        .map(|(_, p, v)| {
            [
                [p[0], p[1], floor + 1.0],
                [p[0] + v[0], p[1] + v[1], floor + 1.0],
            ]
        })
        .collect();
    let mut markers = vec![encode::MarkerRef {
        ns: "people",
        id: 0,
        kind: 0,
        action: 3,
        position: [0.0; 3],
        scale: [0.0; 3],
        rgba: [0.0; 4],
        lifetime_s: 0.0,
        points: &[],
        text: "",
    }];
    for ((id, p, _), arrow) in people.iter().zip(&arrows) {
        markers.push(encode::MarkerRef {
            ns: "people",
            id: 2 * *id as i32,
            kind: 3,
            action: 0,
            position: [p[0], p[1], floor + 0.85],
            scale: [0.6, 0.6, 1.7],
            rgba: [1.0, 0.55, 0.1, 0.6],
            lifetime_s: 0.0,
            points: &[],
            text: "",
        });
        markers.push(encode::MarkerRef {
            ns: "people",
            id: 2 * *id as i32 + 1,
            kind: 0,
            action: 0,
            position: [0.0; 3],
            scale: [0.05, 0.12, 0.15],
            rgba: [1.0, 0.55, 0.1, 1.0],
            lifetime_s: 0.0,
            points: arrow,
            text: "",
        });
    }
    encode::marker_array(f.stamp_ns, MAP_FRAME, &markers)
}

/// Labels are 0..=4; anything else (there is none in a valid table) reads as uncertain.
fn encode_label(l: i8) -> u8 {
    u8::try_from(l)
        .ok()
        .filter(|&v| usize::from(v) < LABELS.len())
        .unwrap_or(0)
}

/// One class of a cache frame as an occupancy grid: a square of side 2 x `in_radius_m` around
/// `centre` at `dl_2d_m`, 100 in the cells holding a point of `label`, 0 elsewhere.
struct ClassGrid {
    resolution: f32,
    cells: u32,
    origin: [f64; 3],
    data: Vec<i8>,
}

impl ClassGrid {
    fn as_ref(&self, stamp_ns: i64) -> encode::GridRef<'_> {
        encode::GridRef {
            stamp_ns,
            frame_id: MAP_FRAME,
            resolution: self.resolution,
            width: self.cells,
            height: self.cells,
            origin: self.origin,
            data: &self.data,
        }
    }
}

fn class_grid(
    f: &crate::sogm::Frame2d,
    label: i8,
    centre: [f64; 2],
    sc: &crate::sogm::SogmConfig,
) -> ClassGrid {
    // Cell arithmetic in f64 on the f32 resolution the message carries, so that a reader of
    // the message rasterises the cache to the same cells.
    let res = f64::from(sc.dl_2d_m);
    let radius = f64::from(sc.in_radius_m);
    let cells = (2.0 * radius / res).ceil().max(1.0) as u32;
    let origin = [centre[0] - radius, centre[1] - radius, 0.0];
    let mut data = vec![0i8; (cells * cells) as usize];
    for (p, l) in f.xy.iter().zip(&f.label) {
        if *l != label {
            continue;
        }
        let cx = ((f64::from(p[0]) - origin[0]) / res).floor();
        let cy = ((f64::from(p[1]) - origin[1]) / res).floor();
        if cx >= 0.0 && cy >= 0.0 && cx < f64::from(cells) && cy < f64::from(cells) {
            data[cy as usize * cells as usize + cx as usize] = 100;
        }
    }
    ClassGrid {
        resolution: sc.dl_2d_m,
        cells,
        origin,
        data,
    }
}

/// A model's predicted dynamic channel for every frame with a full horizon, on each sample's
/// SOGM grid (centred on the lidar, axis-aligned: no augmentation).
#[derive(Default)]
struct Predictions {
    /// Frame -> (cell centre of cell (0, 0), [layer][i * grid + j] probabilities).
    frames: BTreeMap<i32, ([f64; 2], Vec<Vec<f32>>)>,
    grid: usize,
    dl: f32,
    /// (seconds ahead, layer index) of the per-second topics.
    seconds: Vec<(usize, usize)>,
    /// Frame -> the risk map of its prediction, its maximum over the layers, on the same grid.
    risk: BTreeMap<i32, Vec<f32>>,
}

impl Predictions {
    /// `layer` (None: the maximum over the horizon) as an OccupancyGrid: ROS grids are row-major
    /// in y, the SOGM's cells (i, j) are (x, y).
    fn grid(&self, corner: [f64; 2], layers: &[Vec<f32>], layer: Option<usize>) -> ClassGrid {
        let g = self.grid;
        let at = |i: usize, j: usize| -> f32 {
            match layer {
                Some(l) => layers[l][i * g + j],
                None => layers.iter().map(|v| v[i * g + j]).fold(0.0, f32::max),
            }
        };
        let mut data = vec![0i8; g * g];
        for i in 0..g {
            for j in 0..g {
                data[j * g + i] = (at(i, j).clamp(0.0, 1.0) * 100.0).round() as i8;
            }
        }
        let half = f64::from(self.dl) / 2.0;
        ClassGrid {
            resolution: self.dl,
            cells: g as u32,
            origin: [corner[0] - half, corner[1] - half, 0.0],
            data,
        }
    }
}

fn predictions(
    wh: &Warehouse,
    src: &mut crate::sogm::sample::SampleSource,
    sc: &crate::sogm::SogmConfig,
    dir: &Path,
    risk_cfg: &crate::risk::RiskConfig,
    (lo, hi): (i64, i64),
) -> Result<Predictions, ExportError> {
    let bad = |msg: String| ExportError::Usage(format!("model {}: {msg}", dir.display()));
    let builder =
        crate::risk::RiskBuilder::new(risk_cfg, sc.dl_2d_m).map_err(|e| bad(e.to_string()))?;
    let net = crate::eval::sogm::Predictor::load(dir, sc).map_err(|e| bad(e.to_string()))?;
    let sc = &net.samples(sc);
    if sc.tracker_frames > 0 {
        src.set_permanent(crate::sogm::tracker_mask(wh, &src.session)?);
    }
    let limits = crate::sogm::neighbour_limits(wh, src, sc)?;
    let ticks = crate::sogm::sample::ticks(sc);
    let (g, layers) = (ticks.len(), sc.n_2d_layers);
    let dt = sc.horizon_s / layers.max(1) as f32;
    let seconds = (1..=sc.horizon_s.floor() as usize)
        .map(|s| (s, ((s as f32 / dt).round() as usize).clamp(1, layers) - 1))
        .collect();
    let (mut frames, mut risk) = (BTreeMap::new(), BTreeMap::new());
    let in_range = |k: &usize| (lo..hi).contains(&src.frames[*k].stamp_ns);
    for k in src.valid(sc).into_iter().filter(in_range) {
        let s = src.sample(k, sc, 0, &limits, false);
        // Shown calibrated; the risk reads what the planner reads (`[risk] calibrated`).
        let raw = net.predict(&s, layers);
        let probs = net.calibrated(raw.clone(), layers);
        let risk_in = if risk_cfg.calibrated {
            probs.clone()
        } else {
            raw
        };
        let cells = g * g;
        let dynamic: Vec<Vec<f32>> = (0..layers.min(probs.len() / (3 * cells)))
            .map(|l| probs[(l * 3 + 2) * cells..(l * 3 + 3) * cells].to_vec())
            .collect();
        // The risk the planner would read from this prediction (`risk::RiskBuilder`).
        let m = builder
            .compute(&crate::risk::Sogm::predicted(
                &s,
                sc,
                src.frames[k].stamp_ns,
                risk_in,
            ))
            .map_err(|e| bad(e.to_string()))?;
        let merged: Vec<f32> = (0..cells)
            .map(|c| {
                (0..m.layers)
                    .map(|l| m.risk[l * cells + c])
                    .fold(0.0, f32::max)
            })
            .collect();
        risk.insert(s.frame, merged);
        let first = [
            s.origin[0] + f64::from(ticks[0]),
            s.origin[1] + f64::from(ticks[0]),
        ];
        frames.insert(s.frame, (first, dynamic));
    }
    Ok(Predictions {
        frames,
        grid: g,
        dl: sc.dl_2d_m,
        seconds,
        risk,
    })
}
