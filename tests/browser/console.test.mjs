// The operator console in Debian's chromium (headless, driven by
// playwright-core) against a real polarigd on the embedded simulated rig:
// a wrong token, an operator's session and capture (15 thumbnails, the QC
// verdict), a queue with a hold, a viewer, and the page riding out a daemon
// restart. Screenshots of every step go to $SCREENSHOT_DIR; the figures
// (first paint, event-to-thumbnail) are printed and written to
// $SCREENSHOT_DIR/metrics.json, not asserted tightly (docs/console.md).
import { after, before, test } from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';
import { OPERATOR_TOKEN, VIEWER_TOKEN, startDaemon } from './daemon.mjs';

const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';
const SHOTS_DIR = process.env.SCREENSHOT_DIR || path.join(os.tmpdir(), 'polarig-console-screenshots');
const POLARIGD = process.env.POLARIGD;
const SOURCE_DIR = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '../..');

let daemon;
let browser;
let operator; // the operator's page, kept across the steps
const figures = {};

// Full-page screenshots; the sticky top bar is pinned to the top for them
// (a full-page capture would otherwise draw it where the viewport ended).
async function snap(page, name) {
  await page.addStyleTag({ content: '.topbar { position: static !important; }' });
  await page.screenshot({ path: path.join(SHOTS_DIR, `${name}.png`), fullPage: true });
}

async function login(page, token) {
  await page.goto(`${daemon.base}/`);
  await page.locator('#login-token').waitFor({ state: 'visible', timeout: 10000 });
  await page.fill('#login-token', token);
  await page.click('#login-form button[type=submit]');
}

function median(xs) {
  const s = [...xs].sort((a, b) => a - b);
  return s.length ? s[Math.floor(s.length / 2)] : NaN;
}

before(async () => {
  fs.rmSync(SHOTS_DIR, { recursive: true, force: true }); // only this run's pictures
  fs.mkdirSync(SHOTS_DIR, { recursive: true });
  daemon = await startDaemon(POLARIGD);
  browser = await chromium.launch({ executablePath: CHROMIUM, timeout: 30000 });
});

after(async () => {
  if (browser) await browser.close();
  if (daemon) {
    await daemon.stop();
    if (process.exitCode) console.log(`polarigd log tail:\n${daemon.logText()}`);
    daemon.cleanup();
  }
  fs.writeFileSync(path.join(SHOTS_DIR, 'metrics.json'), `${JSON.stringify(figures, null, 2)}\n`);
  console.log(`screenshots and metrics.json in ${SHOTS_DIR}`);
});

test('a wrong token comes back to the login page with the reason in words', async () => {
  const ctx = await browser.newContext({ viewport: { width: 1600, height: 1000 } });
  const page = await ctx.newPage();
  await login(page, 'not-a-token');
  await page.locator('#login-reason').filter({ hasText: 'bad_token' }).waitFor({ timeout: 15000 });
  assert.match(await page.textContent('#login-reason'), /not accepted/);
  assert.equal(await page.isVisible('#app'), false);
  assert.equal(await page.evaluate(() => sessionStorage.getItem('polarig.token')), null);
  await snap(page, '01-wrong-token');
  await ctx.close();
});

test('an operator logs in and sees the rig; first paint measured on reload', async () => {
  const ctx = await browser.newContext({ viewport: { width: 1920, height: 1200 } });
  operator = await ctx.newPage();
  await login(operator, OPERATOR_TOKEN);
  await operator.locator('#rig-state').filter({ hasText: /IDLE|FAULT/ }).waitFor({ timeout: 15000 });
  await operator.locator('#devices tbody tr').first().waitFor({ timeout: 10000 });
  assert.equal(await operator.locator('#devices tbody tr').count(), 5); // 2 cameras, light, polarizer, trigger
  assert.equal(await operator.isVisible('#sim-form'), true);
  assert.match(await operator.textContent('#role'), /OPERATOR/);
  await snap(operator, '02-operator-logged-in');

  // The console as an operator opens it again (token kept in the tab).
  await operator.reload();
  await operator.locator('#rig-state').filter({ hasText: /IDLE|FAULT/ }).waitFor({ timeout: 15000 });
  // The paint entry is queued after the frame is drawn, which on a loaded
  // machine can be later than the DOM holding the state: wait for it.
  await operator.waitForFunction(() => performance.getEntriesByName('first-contentful-paint').length > 0, null, { timeout: 10000 })
    .catch(() => {});
  const paint = await operator.evaluate(() => {
    const fcp = performance.getEntriesByName('first-contentful-paint')[0];
    return { firstContentfulPaintMs: fcp ? fcp.startTime : null, consoleReadyMs: window.polarigMetrics.consoleReadyMs };
  });
  figures.firstContentfulPaintMs = paint.firstContentfulPaintMs;
  figures.consoleReadyMs = paint.consoleReadyMs;
  console.log(`first contentful paint ${paint.firstContentfulPaintMs?.toFixed(0)} ms; rig state on screen ${paint.consoleReadyMs?.toFixed(0)} ms after navigation (target <= 1000 ms)`);
  assert.ok(paint.firstContentfulPaintMs !== null, 'chromium reported no first-contentful-paint');
});

// Sends one JSON-RPC call over a WebSocket of its own from inside `page`
// (logged in with `token`); resolves the answer's error or result.
function rawCall(page, token, method, params) {
  return page.evaluate(([tok, m, p]) => new Promise((resolve) => {
    const ws = new WebSocket(`ws://${location.host}/rpc`);
    ws.onopen = () => ws.send(JSON.stringify({ jsonrpc: '2.0', id: 1, method: 'auth.login', params: { token: tok } }));
    ws.onmessage = (msg) => {
      const r = JSON.parse(msg.data);
      if (r.id === 1) ws.send(JSON.stringify({ jsonrpc: '2.0', id: 2, method: m, params: p }));
      if (r.id === 2) { ws.close(); resolve(r.error || r.result); }
    };
    setTimeout(() => resolve('no answer in 10 s'), 10000);
  }), [token, method, params]);
}

test('the operator takes the rig lock; another console is locked out; manual device control', async () => {
  const page = operator;
  await page.fill('#lock-owner', 'ana');
  await page.click('#lock-take');
  await page.locator('#lock-holder').filter({ hasText: 'LOCKED BY ana (this console)' }).waitFor({ timeout: 10000 });
  assert.match(await page.getAttribute('#lock-box', 'class'), /lock-mine/);
  assert.equal(await page.isDisabled('#lock-release'), false);

  // Manual control while idle, with the lock's key (else -32004 locked).
  await page.selectOption('#manual-pattern', 'point');
  await page.fill('#manual-led', '7');
  await page.click('#manual-light-form button[type=submit]');
  await page.locator('#manual-result').filter({ hasText: 'leds: point:7' }).waitFor({ timeout: 10000 });
  await page.selectOption('#manual-polarizer-state', 'parallel');
  await page.click('#manual-polarizer-form button[type=submit]');
  await page.locator('#manual-result').filter({ hasText: 'polarizer: parallel' }).waitFor({ timeout: 10000 });
  // A pattern the light refuses is shown in words.
  await page.fill('#manual-led', '100000');
  await page.click('#manual-light-form button[type=submit]');
  await page.locator('#error-banner').filter({ hasText: 'unknown_pattern' }).waitFor({ timeout: 10000 });
  await page.selectOption('#manual-pattern', 'dark');
  await page.click('#manual-light-form button[type=submit]');
  await page.locator('#manual-result').filter({ hasText: 'leds: dark' }).waitFor({ timeout: 10000 });
  await snap(page, '02b-lock-and-manual-control');

  // Another operator's console: the holder large, its controls off, and
  // the daemon refuses a change without the key anyway.
  const ctx = await browser.newContext({ viewport: { width: 1600, height: 1000 } });
  const other = await ctx.newPage();
  await login(other, OPERATOR_TOKEN);
  await other.locator('#lock-holder').filter({ hasText: /^LOCKED BY ana$/ }).waitFor({ timeout: 15000 });
  assert.match(await other.getAttribute('#lock-box', 'class'), /lock-other/);
  assert.equal(await other.isDisabled('#lock-take'), true);
  assert.equal(await other.isDisabled('#lock-release'), true);
  const enabled = await other.evaluate(() => [...document.querySelectorAll('.ctl')].filter((e) => !e.disabled).map((e) => e.id || e.textContent));
  assert.deepEqual(enabled, [], `controls usable while another holds the lock: ${enabled}`);
  const refused = await rawCall(other, OPERATOR_TOKEN, 'devices.set', { id: 'polarizer', state: 'cross' });
  assert.equal(refused.code, -32004, JSON.stringify(refused));
  // Its event log starts before it connected: the lock taken, from events.history.
  await other.locator('#event-log li.history', { hasText: 'lock.changed' }).first().waitFor({ timeout: 10000 });
  await snap(other, '02c-locked-out');
  await ctx.close();
});

// A take on the simulated rig can fail when the machine is loaded (a sim
// camera renders each frame on the CPU; a frame later than its deadline is
// re-shot up to sequencer.max_retries, then the take fails naming the camera).
// The page must show that in words; the test then captures again, at most
// MAX_TAKE_ATTEMPTS times, and says so.
const MAX_TAKE_ATTEMPTS = 3;
const takeIds = {};

// Waits until a take of `expression` other than `previousId` has ended in
// the strip; returns [take_id, status].
async function takeEnd(page, expression, previousId, timeoutMs) {
  const handle = await page.waitForFunction(([expr, prev]) => {
    const m = document.querySelector('#take-title').textContent.match(/^Take (\w+): (\S+) \((.*)\)$/);
    return m && m[3] === expr && m[2] !== prev ? [m[2], m[1]] : null;
  }, [expression, previousId], { timeout: timeoutMs });
  return handle.jsonValue();
}

test('open a session, capture an expression: 15 thumbnails arrive, then the QC verdict', async () => {
  const page = operator;
  await page.fill('#session-subject', 'emily');
  await page.fill('#session-operator', 'ana');
  await page.click('#session-form button[type=submit]');
  await page.locator('#session-current').filter({ hasText: 'emily' }).waitFor({ timeout: 15000 });
  await page.locator('#session-current').filter({ hasText: 'operator ana' }).waitFor({ timeout: 10000 });
  await snap(page, '03-session-open');

  let takeId = null;
  let previous = null;
  for (let attempt = 1; attempt <= MAX_TAKE_ATTEMPTS && !takeId; attempt += 1) {
    await page.locator('#capture-form button[type=submit]:not([disabled])').waitFor({ timeout: 15000 });
    await page.fill('#capture-expression', 'smile');
    await page.click('#capture-form button[type=submit]');
    const [id, status] = await takeEnd(page, 'smile', previous, 60000);
    previous = id;
    if (status === 'complete') {
      takeId = id;
    } else {
      const why = await page.textContent('#qc-verdict');
      assert.match(why, new RegExp(`${id}: Take ${status}`), 'a failed take is shown with its status');
      await snap(page, `04-take-${id}-${status}`);
      console.log(`take ${id} ended ${status} (machine load?): "${why}"; capturing again`);
    }
  }
  assert.ok(takeId, `no complete take in ${MAX_TAKE_ATTEMPTS} attempts`);
  takeIds.smile = takeId;
  const thumbs = page.locator('#strip .shot.done img.thumb');
  try {
    await page.waitForFunction(() => document.querySelectorAll('#strip .shot.done img.thumb').length === 15, null, { timeout: 30000 });
  } catch (e) {
    await snap(page, '04-take-strip-FAILED');
    const cells = await page.evaluate(() => [...document.querySelectorAll('#strip .shot')].map((c) => `${c.className} ${c.title}`));
    throw new Error(`${e.message}\ncells: ${cells.join('\n')}`);
  }
  assert.equal(await thumbs.count(), 15);
  const labels = await page.locator('#strip .shot .shot-label').allTextContents();
  assert.ok(labels.every((l) => /^(dark|full|[xyz][+-]|point:\d+) (cross|parallel)$/.test(l)), labels.join('|'));
  const sat = await page.locator('#strip .shot .shot-sat').allTextContents();
  assert.ok(sat.every((x) => /^saturated /.test(x)), sat.join('|'));
  await snap(page, '04-take-strip');

  await page.locator('#qc-verdict').filter({ hasText: takeId }).filter({ hasText: /QC OK|RETAKE ADVISED/ }).waitFor({ timeout: 120000 });
  await page.locator('#qc-previews img').first().waitFor({ timeout: 15000 });
  await page.waitForFunction(() => [...document.querySelectorAll('#qc-previews img')].some((i) => i.complete && i.naturalWidth > 0), null, { timeout: 15000 });
  await snap(page, '05-qc-verdict');

  const lat = await page.evaluate((id) => window.polarigMetrics.thumbnails.filter((t) => t.take_id === id).map((t) => t.eventToScreenMs), takeId);
  assert.equal(lat.length, 15);
  figures.thumbnailAfterShotCompletedMs = { median: median(lat), max: Math.max(...lat), all: lat.map((x) => Math.round(x)) };
  console.log(`shot thumbnail on screen after its shot.completed: median ${median(lat).toFixed(0)} ms, max ${Math.max(...lat).toFixed(0)} ms over 15 shots (target <= 300 ms)`);

  // The session and the take ran under ana's lock (the page sent its key); release it.
  await page.click('#lock-release');
  await page.locator('#lock-holder').filter({ hasText: /^not locked$/ }).waitFor({ timeout: 10000 });
  assert.equal(await page.evaluate(() => localStorage.getItem('polarig.lock')), null);
});

test('a queue with a hold shows the prompt large; continue runs the take', async () => {
  const page = operator;
  const prompt = 'Big smile, eyes open';
  await page.fill('#queue-expression', 'blink');
  await page.check('#queue-hold');
  await page.fill('#queue-prompt', prompt);
  await page.click('#queue-form button[type=submit]');
  await page.locator('#queue-items').filter({ hasText: 'blink' }).waitFor({ timeout: 10000 });
  let takeId = null;
  let previous = null;
  // A failed take puts its item back at the queue's front (hold and prompt
  // kept) and stops the queue: start it again.
  for (let attempt = 1; attempt <= MAX_TAKE_ATTEMPTS && !takeId; attempt += 1) {
    await page.locator('#queue-start:not([disabled])').waitFor({ timeout: 15000 });
    await page.click('#queue-start');
    await page.locator('#hold').waitFor({ state: 'visible', timeout: 15000 });
    assert.equal((await page.textContent('#hold-prompt')).trim(), prompt);
    await page.locator('#rig-state').filter({ hasText: 'HOLDING' }).waitFor({ timeout: 10000 });
    if (attempt === 1) await snap(page, '06-hold-prompt');
    await page.locator('#queue-continue:not([disabled])').waitFor({ timeout: 5000 });
    await page.click('#queue-continue');
    await page.locator('#hold').waitFor({ state: 'hidden', timeout: 15000 });
    const [id, status] = await takeEnd(page, 'blink', previous, 60000);
    previous = id;
    if (status === 'complete') takeId = id;
    else console.log(`queued take ${id} ended ${status} (machine load?); starting the queue again`);
  }
  assert.ok(takeId, `no complete queued take in ${MAX_TAKE_ATTEMPTS} attempts`);
  takeIds.blink = takeId;
  await snap(page, '07-after-continue');
});

test('a viewer sees the take and cannot start one', async () => {
  const ctx = await browser.newContext({ viewport: { width: 1600, height: 1000 } });
  const page = await ctx.newPage();
  await login(page, VIEWER_TOKEN);
  await page.locator('#role').filter({ hasText: 'VIEWER' }).waitFor({ timeout: 15000 });
  await page.locator('#session-takes').filter({ hasText: takeIds.smile }).waitFor({ timeout: 15000 });
  await page.locator('#qc-verdict').filter({ hasText: takeIds.blink }).waitFor({ timeout: 15000 });
  // The last take's strip, from its take.json: the viewer came after it.
  await page.locator('#take-title').filter({ hasText: takeIds.blink }).waitFor({ timeout: 15000 });
  await page.waitForFunction(() => document.querySelectorAll('#strip .shot.done img.thumb').length === 15, null, { timeout: 15000 });
  assert.equal(await page.isDisabled('#capture-form button[type=submit]'), true);
  // The event log holds what happened before the viewer came (events.history),
  // in seq order (newest first) and each event once.
  await page.locator('#event-log li.history', { hasText: takeIds.smile }).first().waitFor({ timeout: 10000 });
  const seqs = await page.evaluate(() => [...document.querySelectorAll('#event-log li')].map((li) => Number(li.dataset.seq)));
  assert.ok(seqs.length > 30, `only ${seqs.length} events in the viewer's log`);
  assert.deepEqual(seqs, [...seqs].sort((a, b) => b - a), 'the log is newest first');
  assert.equal(new Set(seqs).size, seqs.length, 'an event is shown once');
  assert.equal(await page.isDisabled('#lock-take'), true);
  const enabled = await page.evaluate(() => [...document.querySelectorAll('.ctl')].filter((e) => !e.disabled).map((e) => e.id || e.textContent));
  assert.deepEqual(enabled, [], `controls a viewer could use: ${enabled}`);
  // The take browser opens a take for a viewer too.
  await page.locator('#browse-takes button', { hasText: takeIds.smile }).click();
  await page.waitForFunction(() => document.querySelectorAll('#browse-detail img.thumb').length === 15, null, { timeout: 15000 });
  // And the server refuses a viewer's capture.start whatever the page does.
  const refusal = await rawCall(page, VIEWER_TOKEN, 'capture.start', { expression: 'sneaky' });
  assert.equal(refusal.code, -32005, JSON.stringify(refusal));
  assert.equal(refusal.data.reason, 'read_only');
  await snap(page, '08-viewer');
  await ctx.close();
});

test('pause after this take, resume, and abort, from the capture buttons', async () => {
  const page = operator;
  const queue = async (names) => {
    for (const n of names) {
      await page.fill('#queue-expression', n);
      await page.click('#queue-form button[type=submit]');
      await page.locator('#queue-items').filter({ hasText: n }).waitFor({ timeout: 10000 });
    }
  };
  await queue(['brows-up', 'jaw-open', 'pucker']);
  await page.click('#queue-start');
  await page.locator('#pause-deferred:not([disabled])').waitFor({ timeout: 10000 });
  await page.click('#pause-deferred');
  await page.locator('#rig-state').filter({ hasText: 'PAUSED' }).waitFor({ timeout: 30000 });
  await snap(page, '09-paused');
  await page.click('#resume');
  await page.locator('#rig-state').filter({ hasText: /CAPTURING|IDLE|FAULT/ }).waitFor({ timeout: 15000 });
  const queueAtRest = () => page.waitForFunction(() => document.querySelector('#queue-running').textContent === 'stopped'
    && /^(IDLE|FAULT)$/.test(document.querySelector('#rig-state').textContent), null, { timeout: 60000 });
  for (let attempt = 1; ; attempt += 1) {
    await queueAtRest();
    const left = await page.locator('#queue-items li').count();
    if (left === 0) break;
    // A take that failed under load goes back to the queue's front and stops it.
    assert.ok(attempt < MAX_TAKE_ATTEMPTS, `the queue stopped ${attempt} times with ${left} items left`);
    console.log(`queue stopped with ${left} items left (a take failed under load?); starting it again`);
    await page.click('#queue-start');
    await page.locator('#queue-running').filter({ hasText: 'running' }).waitFor({ timeout: 15000 });
  }

  await queue(['smirk', 'frown']);
  await page.click('#queue-start');
  await page.locator('#abort:not([disabled])').waitFor({ timeout: 10000 });
  await page.click('#abort');
  await page.locator('#queue-running').filter({ hasText: 'stopped' }).waitFor({ timeout: 30000 });
  await page.locator('#rig-state').filter({ hasText: /IDLE|FAULT/ }).waitFor({ timeout: 30000 });
  // The abort stopped the queue: frown, at least, was never captured.
  assert.match(await page.textContent('#queue-items'), /frown/);
  await snap(page, '10-aborted');
  await page.click('#queue-clear');
  await page.locator('#queue-items li').first().waitFor({ state: 'detached', timeout: 10000 });
});

test('a simulated device fault is shown in words, and cleared', async () => {
  const page = operator;
  await page.selectOption('#sim-device', 'polarizer');
  await page.selectOption('#sim-fault', 'disconnect');
  await page.click('#sim-form button[type=submit]');
  const row = page.locator('#devices tbody tr', { has: page.locator('td.dev-id', { hasText: /^polarizer$/ }) });
  const stateIs = (want) => page.waitForFunction((w) => [...document.querySelectorAll('#devices tbody tr')]
    .some((tr) => tr.querySelector('.dev-id').textContent === 'polarizer' && tr.querySelector('.dev-state').textContent === w), want, { timeout: 15000 });
  await stateIs('disconnected');
  await page.locator('#rig-state').filter({ hasText: 'FAULT' }).waitFor({ timeout: 15000 });
  const words = await row.locator('td').nth(3).textContent();
  assert.ok(words.length > 10, `what is wrong, in words: "${words}"`);
  await snap(page, '11-device-fault');
  await page.selectOption('#sim-fault', 'reconnect');
  await page.click('#sim-form button[type=submit]');
  await stateIs('ok');
  await page.locator('#rig-state').filter({ hasText: 'IDLE' }).waitFor({ timeout: 15000 });
});

test('the page says "disconnected" while polarigd restarts, then reconnects by itself', async () => {
  const page = operator;
  await daemon.stop();
  await page.locator('#connection').filter({ hasText: 'DISCONNECTED' }).waitFor({ timeout: 15000 });
  await snap(page, '12-disconnected');
  await daemon.restart();
  await page.locator('#connection').filter({ hasText: /^connected$/ }).waitFor({ timeout: 30000 });
  // Re-read after the restart: the session was closed by recovery.
  await page.locator('#session-current').filter({ hasText: 'No session open' }).waitFor({ timeout: 15000 });
  await page.locator('#rig-state').filter({ hasText: /IDLE|FAULT/ }).waitFor({ timeout: 10000 });
  // The log says the daemon is a new run and shows that run's events once.
  await page.locator('#event-log li.divider', { hasText: 'polarigd restarted' }).waitFor({ timeout: 10000 });
  await snap(page, '13-reconnected');
});

// The embedded rig's config with a calibration file, so its takes get
// geometry (docs/reconstruction.md "Geometry"). The file holds the sim
// cameras' own calibration (what they render with), not a solve of a
// ChArUco take: this tests the console's mesh path, not the calibration
// (tests/sim/geometry_accuracy_test.cpp measures that end to end).
function writeCalibratedRig(dir) {
  const rig = JSON.parse(fs.readFileSync(path.join(SOURCE_DIR, 'config/rig.sim.json'), 'utf8'));
  const cameras = rig.devices.filter((d) => d.kind === 'camera').map((d) => {
    const c = d.calibration;
    return {
      id: d.id, width: c.width, height: c.height, intrinsics: { fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy },
      distortion: c.distortion || [0, 0, 0, 0, 0], rotation: c.rotation, translation: c.translation,
    };
  });
  fs.writeFileSync(path.join(dir, 'calibration.json'), JSON.stringify({
    format: 'polarig.calibration/1', id: 'browser-test:sim-cameras', created: new Date().toISOString(), cameras,
  }, null, 2));
  rig.calibration = 'calibration.json';
  const file = path.join(dir, 'rig.calibrated.json');
  fs.writeFileSync(file, JSON.stringify(rig, null, 2));
  return file;
}

test('a calibrated rig: the geometry of its take is shown (preview, mesh.ply, the 3D view)', async () => {
  const page = operator;
  await daemon.stop();
  await page.locator('#connection').filter({ hasText: 'DISCONNECTED' }).waitFor({ timeout: 15000 });
  await daemon.restart(['--config', writeCalibratedRig(daemon.dir)]);
  await page.locator('#connection').filter({ hasText: /^connected$/ }).waitFor({ timeout: 60000 });
  await page.locator('#session-form button[type=submit]:not([disabled])').waitFor({ timeout: 15000 });
  await page.fill('#session-subject', 'geo');
  await page.click('#session-form button[type=submit]');
  await page.locator('#session-current').filter({ hasText: 'geo' }).waitFor({ timeout: 15000 });
  let takeId = null;
  let previous = null;
  for (let attempt = 1; attempt <= MAX_TAKE_ATTEMPTS && !takeId; attempt += 1) {
    await page.locator('#capture-form button[type=submit]:not([disabled])').waitFor({ timeout: 15000 });
    await page.fill('#capture-expression', 'neutral');
    await page.click('#capture-form button[type=submit]');
    const [id, status] = await takeEnd(page, 'neutral', previous, 60000);
    previous = id;
    if (status === 'complete') takeId = id;
    else console.log(`calibrated take ${id} ended ${status} (machine load?); capturing again`);
  }
  assert.ok(takeId, `no complete calibrated take in ${MAX_TAKE_ATTEMPTS} attempts`);
  const t0 = Date.now();
  await page.locator('#qc-verdict').filter({ hasText: takeId }).filter({ hasText: /QC OK|RETAKE ADVISED/ }).waitFor({ timeout: 150000 });
  figures.calibratedReconstructionSeconds = (Date.now() - t0) / 1000;
  const mesh = page.locator('#qc-previews figure', { hasText: 'cam0 mesh' });
  await mesh.waitFor({ timeout: 15000 });
  await page.waitForFunction(() => [...document.querySelectorAll('#qc-previews figure')]
    .some((f) => /cam0 mesh/.test(f.textContent) && f.querySelector('img') && f.querySelector('img').naturalWidth > 0), null, { timeout: 15000 });
  const href = await mesh.locator('a', { hasText: 'mesh.ply' }).getAttribute('href');
  assert.match(href, /recon\/geometry\/cam0\/mesh\.ply$/);
  const ply = await page.evaluate(async (u) => {
    const r = await fetch(u);
    const b = new Uint8Array(await r.arrayBuffer());
    return { status: r.status, head: new TextDecoder().decode(b.slice(0, 40)), bytes: b.length };
  }, href);
  assert.equal(ply.status, 200);
  assert.match(ply.head, /^ply\nformat binary_little_endian/);
  // The 3D view: mesh.ply parsed by console/mesh.js and drawn with WebGL.
  await mesh.locator('button.mesh-3d').click();
  const view = await page.waitForFunction(() => {
    const c = document.querySelector('#qc-previews canvas.mesh-view[data-lit]');
    if (c) return { vertices: Number(c.dataset.vertices), triangles: Number(c.dataset.triangles), lit: Number(c.dataset.lit) };
    const bad = document.querySelector('#qc-previews .mesh-status.bad');
    return bad ? { error: bad.textContent } : null;
  }, null, { timeout: 60000 }).then((h) => h.jsonValue());
  assert.equal(view.error, undefined, view.error);
  assert.ok(view.vertices > 1000 && view.triangles > 1000, JSON.stringify(view));
  assert.ok(view.lit > 0.02, `the mesh covers ${view.lit} of the 3D view`);
  figures.meshView = view;
  await snap(page, '14-geometry');
  console.log(`calibrated take ${takeId}: geometry shown ${figures.calibratedReconstructionSeconds.toFixed(1)} s after the take ended; mesh.ply ${ply.bytes} bytes`);
});
