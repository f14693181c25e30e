// Headless Chromium (Debian's /usr/bin/chromium, driven by playwright-core) opens
// view.html on a .glb served from localhost and saves a screenshot: a real viewer
// (three.js's GLTFLoader) reading and animating the file. Usage: node shoot.mjs URL PNG
import { chromium } from "playwright-core";
const [url, png] = process.argv.slice(2);
const browser = await chromium.launch({ executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
    args: ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"] });
const page = await browser.newPage({ viewport: { width: 960, height: 720 } });
const logs = [];
page.on("console", (m) => logs.push(m.text()));
page.on("pageerror", (e) => logs.push(String(e)));
await page.goto(url);
await page.waitForFunction(() => window.done === true, null, { timeout: 120000 });
const result = await page.evaluate(() => ({ error: window.error, info: window.info }));
await page.screenshot({ path: png });
await browser.close();
console.log(JSON.stringify(result));
for (const l of logs) console.log("  console:", l);
process.exit(result.error ? 1 : 0);
