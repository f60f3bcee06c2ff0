// Screenshot of the Rerun web viewer (headless Chromium, software WebGL) after it has loaded a
// recording. Usage: node verify_screenshot.js URL OUT.png [WAIT_MS]  (see verify_screenshot.sh)
const { chromium } = require('playwright-core');
(async () => {
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    headless: true,
    // No network here: these keep Chromium from trying to reach Google's services.
    args: ['--no-sandbox', '--disable-background-networking', '--disable-component-update',
      '--disable-sync', '--no-first-run', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
      '--ignore-gpu-blocklist'],
  });
  const page = await browser.newPage({ viewport: { width: 1600, height: 1000 } });
  await page.goto(process.argv[2]);
  // The wasm viewer compiles and decodes video in software: give it time, keep the last frame.
  await page.waitForTimeout(parseInt(process.argv[4] || '90000', 10));
  await page.screenshot({ path: process.argv[3] });
  await browser.close();
})().catch((e) => { console.error(e); process.exit(1); });
