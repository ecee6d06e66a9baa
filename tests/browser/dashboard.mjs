// Drives the dashboard in Debian's Chromium for tests/dashboard.rs:
//   node dashboard.mjs URL SCREENSHOT [API_KEY] [MARKERS]
// Loads the page, gives it the key when it asks, waits for MARKERS
// relocalized queries on the plot, hovers one, takes a screenshot, and
// prints what the page shows as one JSON line (the Rust test judges it).
import { chromium } from "playwright-core";

const [url, shot, key, markersArg] = process.argv.slice(2);
const markers = parseInt(markersArg || "0", 10);
const browser = await chromium.launch({
  executablePath: process.env.PLACEMAP_CHROMIUM || "/usr/bin/chromium",
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
const out = { console: [], pageErrors: [] };
try {
  const page = await browser.newPage({ viewport: { width: 1440, height: 1000 } });
  page.on("console", (m) => { if (m.type() === "error") out.console.push(m.text()); });
  page.on("pageerror", (e) => out.pageErrors.push(String(e)));
  await page.goto(url);
  if (key) {
    await page.waitForSelector("#auth:not([hidden])", { timeout: 15000 });
    out.authShown = true;
    out.authWhy = await page.textContent("#auth-why");
    await page.fill("#key", key);
    await page.click("#key-save");
  }
  await page.waitForSelector("body[data-loaded=true]", { timeout: 20000 });
  await page.waitForFunction((n) => document.querySelectorAll("#plot .query-marker").length >= n, markers, { timeout: 20000 });
  // a rate needs two samples of the counters
  await page.waitForFunction(() => document.querySelector('dd[data-metric="lookup_rate"]').textContent !== "–", null, { timeout: 20000 });
  const all = (sel) => page.$$eval(sel, (es) => es.map((e) => e.textContent.trim()));
  out.maps = await page.$$eval("#maps tbody tr", (es) => es.map((e) => e.dataset.map));
  out.selected = await page.$$eval("#maps tbody tr.selected", (es) => es.map((e) => e.dataset.map));
  out.sessions = await page.$$eval("#sessions tbody tr", (es) => es.map((e) => [...e.children].map((c) => c.textContent.trim())));
  out.polylines = await page.$$eval("#plot polyline.track", (es) => es.map((e) => e.getAttribute("points").split(" ").length));
  out.keyframes = await page.$$eval("#plot circle.keyframe", (es) => es.map((e) => Number(e.dataset.id)));
  out.markers = await page.$$eval("#plot .query-marker", (es) => es.map((e) => ({
    seq: Number(e.dataset.seq), class: e.getAttribute("class"), title: e.querySelector("title").textContent })));
  out.matches = await page.$$eval("#plot line.match", (es) => es.length);
  out.queries = await page.$$eval("#queries tbody tr", (es) => es.map((e) => [...e.children].map((c) => c.textContent.trim())));
  out.metrics = Object.fromEntries(await page.$$eval("#metrics dd", (es) => es.map((e) => [e.dataset.metric, e.textContent.trim()])));
  out.caption = (await all("#plot-caption"))[0];
  out.status = (await all("#status"))[0];
  // hovering a row marks its arrow on the plot
  const first = await page.$("#queries tbody tr");
  if (first && out.markers.length) {
    const seq = out.markers[0].seq;
    await page.hover(`#queries tbody tr[data-seq="${seq}"]`);
    out.highlighted = await page.$eval(`#plot .query-marker[data-seq="${seq}"]`, (e) => e.classList.contains("highlight"));
  }
  await page.mouse.move(0, 0);
  await page.screenshot({ path: shot, fullPage: true });
} finally {
  await browser.close();
}
console.log(JSON.stringify(out));
