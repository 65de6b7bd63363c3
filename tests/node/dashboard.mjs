// Loads pages of a running `sogm serve` in headless Chromium (Debian's package, driven by
// playwright-core) and prints, per page, what rendered: the HTTP status, JavaScript errors,
// failed requests, rows per table, images with their decoded sizes, SVG element counts, and
// the results of using the filter and the frame slider. With OUT set, a screenshot per page.
//
// usage: node dashboard.mjs URL OUT|- PATH...
import { chromium } from "playwright-core";

const [url, out, ...paths] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  // The machine's network is closed: without these Chromium retries its own services.
  args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
const results = [];
for (const path of paths) {
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
  const errors = [];
  const failed = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  page.on("requestfailed", (r) => failed.push(r.url()));
  page.on("response", (r) => { if (r.status() >= 400) failed.push(`${r.url()} ${r.status()}`); });
  const resp = await page.goto(url + path, { waitUntil: "load", timeout: 180000 });
  const info = async () => page.evaluate(() => ({
    title: document.title,
    ready: document.documentElement.dataset.ready === "1",
    rows: Object.fromEntries([...document.querySelectorAll("table[id]")]
      .map((t) => [t.id, t.querySelectorAll("tbody tr").length])),
    visible_rows: [...document.querySelectorAll("table.filterable tbody tr")].filter((r) => !r.hidden).length,
    images: [...document.images].map((i) => ({ src: i.getAttribute("src"), width: i.naturalWidth, height: i.naturalHeight })),
    svg: Object.fromEntries([...document.querySelectorAll("svg[id]")]
      .map((s) => [s.id, s.querySelectorAll("rect, path").length])),
  }));
  const first = await info();
  const result = { path, status: resp.status(), ...first };
  // As the page opened, before the filter and the slider are used.
  if (out && out !== "-") {
    // One picture per kind of page: the list pages by name, an item page by its kind.
    const parts = path.split("/").filter(Boolean);
    const item = { sessions: "session", reports: "report" };
    const name = parts.length === 0 ? "sessions" : parts.length > 1 && item[parts[0]] ? item[parts[0]] : parts[0];
    await page.screenshot({ path: `${out}/${name}.png`, fullPage: true });
  }
  if (await page.$("#filter")) {
    await page.fill("#filter", "no-such-session-zzz");
    result.rows_filtered_out = (await info()).visible_rows;
    await page.fill("#filter", "");
    result.rows_after_clear = (await info()).visible_rows;
  }
  if (await page.$("#scrub")) {
    const max = await page.$eval("#scrub", (s) => s.max);
    const loaded = page.waitForResponse((r) => r.url().endsWith("/" + max), { timeout: 180000 });
    await page.$eval("#scrub", (s) => { s.value = s.max; s.dispatchEvent(new Event("input")); });
    await loaded;
    await page.waitForFunction(() => { const i = document.getElementById("frame"); return i.complete && i.getAttribute("src").endsWith("/" + document.getElementById("scrub").max); }, null, { timeout: 180000 });
    result.scrub_max = max;
    result.scrubbed = await page.$eval("#frame", (i) => ({ src: i.getAttribute("src"), width: i.naturalWidth }));
    result.stamp = await page.$eval("#stamp", (s) => s.textContent);
  }
  result.errors = errors;
  result.failed = failed;
  results.push(result);
  await page.close();
}
await browser.close();
console.log(JSON.stringify(results));
