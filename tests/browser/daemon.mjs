// Starts the real polarigd on the embedded simulated rig with its HTTP
// listener on a free loopback port and a tokens file, for the browser tests.
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import net from 'node:net';
import os from 'node:os';
import path from 'node:path';

export const OPERATOR_TOKEN = 'op-3f9a1c7e5b2d4860a1b2c3d4e5f60718';
export const VIEWER_TOKEN = 'view-8e7d6c5b4a39281706f5e4d3c2b1a090';

function freePort() {
  return new Promise((resolve, reject) => {
    const srv = net.createServer();
    srv.unref();
    srv.on('error', reject);
    srv.listen(0, '127.0.0.1', () => {
      const { port } = srv.address();
      srv.close(() => resolve(port));
    });
  });
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

export async function startDaemon(binary) {
  if (!binary || !fs.existsSync(binary)) throw new Error(`POLARIGD=${binary} is not a polarigd binary`);
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'polarig-browser.'));
  const tokens = path.join(dir, 'tokens');
  fs.writeFileSync(tokens, `operator ${OPERATOR_TOKEN}\nviewer ${VIEWER_TOKEN}\n`, { mode: 0o600 });
  const port = await freePort();
  const logPath = path.join(dir, 'polarigd.log');
  const args = ['--socket', path.join(dir, 'polarigd.sock'), '--storage', path.join(dir, 'data'),
    '--http', `127.0.0.1:${port}`, '--tokens', tokens, '--log-level', 'info'];
  const base = `http://127.0.0.1:${port}`;
  const logText = () => fs.readFileSync(logPath, 'utf8').slice(-4000);
  let child = null;
  let exited = null;

  // Starts polarigd (again, on the same port, storage and tokens) and waits
  // until its HTTP listener serves the console.
  // extraArgs: e.g. ['--config', FILE] for a rig other than the embedded one.
  async function launch(extraArgs = []) {
    const log = fs.openSync(logPath, 'a');
    exited = null;
    child = spawn(binary, [...args, ...extraArgs], { stdio: ['ignore', log, log] });
    fs.closeSync(log);
    child.on('exit', (code, signal) => { exited = { code, signal }; });
    const deadline = Date.now() + 30000;
    for (;;) {
      if (exited) throw new Error(`polarigd exited during start-up (${JSON.stringify(exited)}):\n${logText()}`);
      try {
        const r = await fetch(`${base}/`, { signal: AbortSignal.timeout(1000) });
        if (r.ok) return;
      } catch { /* not listening yet */ }
      if (Date.now() > deadline) {
        child.kill('SIGKILL');
        throw new Error(`polarigd's HTTP listener did not answer at ${base} within 30 s:\n${logText()}`);
      }
      await sleep(50);
    }
  }

  async function stop() {
    if (!child || exited) return exited;
    child.kill('SIGTERM');
    const until = Date.now() + 20000;
    while (!exited && Date.now() < until) await sleep(50);
    if (!exited) {
      child.kill('SIGKILL');
      while (!exited) await sleep(50);
    }
    return exited;
  }

  await launch();
  return {
    base, dir, port, logText, stop,
    restart: launch,
    cleanup() { fs.rmSync(dir, { recursive: true, force: true }); },
  };
}
