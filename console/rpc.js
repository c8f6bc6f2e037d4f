// JSON-RPC 2.0 over the daemon's WebSocket at /rpc (one message per text
// frame), with auth.login first, a deadline on every call, and reconnection
// with backoff: after each (re)connect `onReady` runs so the page can
// resubscribe and re-read the rig's state.

export class RpcError extends Error {
  constructor(method, error) {
    super(error.message || `error ${error.code}`);
    this.method = method;
    this.code = error.code;
    this.data = error.data || {};
    this.reason = this.data.reason || '';
  }
}

const BACKOFF_MS = [250, 500, 1000, 2000, 4000, 8000];
const CALL_TIMEOUT_MS = 15000;

export class Rpc {
  constructor({ url, token, onEvent, onReady, onState, onAuthFailed }) {
    this.url = url;
    this.token = token;
    this.onEvent = onEvent;
    this.onReady = onReady; // async (loginResult) => void, after every login
    this.onState = onState; // (state, detail) => void: connecting/connected/disconnected
    this.onAuthFailed = onAuthFailed; // (RpcError) => void: the token was refused
    this.nextId = 1;
    this.pending = new Map();
    this.attempt = 0;
    this.stopped = false;
    this.ws = null;
    this.timer = null;
  }

  start() {
    this.stopped = false;
    this.open();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close(1000, 'logged out');
  }

  open() {
    if (this.stopped) return;
    this.onState('connecting', { attempt: this.attempt });
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (e) {
      this.scheduleReconnect(String(e));
      return;
    }
    this.ws = ws;
    ws.onopen = () => this.login(ws);
    ws.onmessage = (m) => this.receive(m.data);
    ws.onclose = (e) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.failPending(new RpcError('', { code: 0, message: 'the connection to polarigd was lost', data: { reason: 'disconnected' } }));
      if (!this.stopped) this.scheduleReconnect(e.reason || `code ${e.code}`);
    };
  }

  async login(ws) {
    try {
      const result = await this.call('auth.login', { token: this.token });
      this.attempt = 0;
      this.onState('connected', result);
      await this.onReady(result || {});
    } catch (e) {
      if (this.ws !== ws) return;
      if (e.code === -32005) {
        this.stopped = true;
        ws.close(1000, 'token refused');
        this.onAuthFailed(e);
      } else {
        // Anything else (a time-out, the daemon stopping): start over.
        ws.close(1000, 'login failed');
      }
    }
  }

  scheduleReconnect(why) {
    const base = BACKOFF_MS[Math.min(this.attempt, BACKOFF_MS.length - 1)];
    const delay = base + Math.floor(Math.random() * base * 0.25);
    this.attempt += 1;
    this.onState('disconnected', { why, retryInMs: delay, attempt: this.attempt });
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.open(), delay);
  }

  failPending(err) {
    for (const p of this.pending.values()) {
      clearTimeout(p.timer);
      p.reject(err);
    }
    this.pending.clear();
  }

  receive(text) {
    let msg;
    try {
      msg = JSON.parse(text);
    } catch {
      return;
    }
    for (const item of Array.isArray(msg) ? msg : [msg]) {
      if (item.method === 'event' && item.id === undefined) {
        this.onEvent(item.params || {});
      } else if (item.id !== undefined && item.id !== null) {
        const p = this.pending.get(item.id);
        if (!p) continue;
        this.pending.delete(item.id);
        clearTimeout(p.timer);
        if (item.error) p.reject(new RpcError(p.method, item.error));
        else p.resolve(item.result);
      }
    }
  }

  call(method, params = {}, timeoutMs = CALL_TIMEOUT_MS) {
    const ws = this.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN) {
      return Promise.reject(new RpcError(method, { code: 0, message: 'not connected to polarigd', data: { reason: 'disconnected' } }));
    }
    const id = this.nextId++;
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => {
        this.pending.delete(id);
        reject(new RpcError(method, { code: 0, message: `no answer to ${method} within ${timeoutMs / 1000} s`, data: { reason: 'timeout' } }));
      }, timeoutMs);
      this.pending.set(id, { resolve, reject, timer, method });
      ws.send(JSON.stringify({ jsonrpc: '2.0', id, method, params }));
    });
  }
}
