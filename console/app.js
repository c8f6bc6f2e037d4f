// The operator's console: one page, fed by polarigd's events over the
// WebSocket at /rpc and its take files under /files. Every method and event
// used here is in docs/protocol.md; every file name in docs/session-format.md.

import { Rpc, RpcError } from './rpc.js';
import { analyse, drawHistogram, loadImage, percent } from './images.js';

const TOKEN_KEY = 'polarig.token';
// The lock key outlives the tab (PROTOCOL.md: "an operator console may
// crash and come back with its key"): localStorage, this origin only.
const LOCK_KEY = 'polarig.lock';
const LOG_LIMIT = 300;
const STATUS_POLL_MS = 2000;
const DEVICES_POLL_MS = 5000;
const THUMB_SIZE = 256;
const TAKE_END = ['take.completed', 'take.failed', 'take.aborted', 'take.interrupted'];

// Figures the browser test reads (docs/console.md "Measured").
const metrics = { thumbnails: [], consoleReadyMs: null, eventsReceived: 0 };
window.polarigMetrics = metrics;

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') e.className = v;
    else if (k === 'text') e.textContent = v;
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else if (k === 'dataset') Object.assign(e.dataset, v);
    else e.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

const state = {
  token: null,
  role: null,
  connected: false,
  info: null,
  status: null,
  devices: [],
  queue: null,
  session: null, // session.get of the open session
  take: null, // the take in progress, or the last one shown in the strip
  lastTake: null, // {take_id, expression, status, path, qc, error}
  deviceFaults: {}, // device id -> the last device.fault message
  stripCamera: null,
  browseSession: null,
  holding: null,
  lock: null, // {key, owner} while this console holds the rig lock
  lastSeq: 0, // the newest event seq seen in this daemon run
  runId: null, // events.history run_id: seq restarts with each daemon run
};

try {
  state.lock = JSON.parse(localStorage.getItem(LOCK_KEY) || 'null');
} catch {
  state.lock = null;
}

let rpc = null;
let statusTimer = null;
let devicesTimer = null;

// --- files ---------------------------------------------------------------

function relativeToRoot(absPath) {
  const root = state.info && state.info.storage_root;
  if (!root || !absPath) return null;
  const prefix = root.endsWith('/') ? root : `${root}/`;
  return absPath.startsWith(prefix) ? absPath.slice(prefix.length) : null;
}

function filesUrl(absPath, query = '') {
  const rel = relativeToRoot(absPath);
  if (rel === null) return null;
  return `/files/${rel.split('/').map(encodeURIComponent).join('/')}${query}`;
}

function previewUrl(absPath, size = THUMB_SIZE) {
  return filesUrl(absPath, `?preview=png&size=${size}`);
}

async function fetchJson(absPath, timeoutMs = 10000) {
  const url = filesUrl(absPath);
  if (!url) throw new Error(`${absPath} is not under the storage root`);
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), timeoutMs);
  try {
    const r = await fetch(url, { headers: { Authorization: `Bearer ${state.token}` }, signal: ctl.signal, cache: 'no-store' });
    if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
    return await r.json();
  } finally {
    clearTimeout(timer);
  }
}

// <img> requests cannot carry a header: the token travels as a cookie
// limited to /files (PROTOCOL.md: a Bearer header or the `token` cookie).
function setFilesCookie(token) {
  if (token) document.cookie = `token=${encodeURIComponent(token)}; path=/files; SameSite=Strict`;
  else document.cookie = 'token=; path=/files; SameSite=Strict; max-age=0';
}

// --- words ---------------------------------------------------------------

const STATE_WORDS = {
  idle: 'IDLE',
  capturing: 'CAPTURING',
  paused: 'PAUSED',
  holding: 'HOLDING',
  fault: 'FAULT',
};

function errorWords(e) {
  if (e instanceof RpcError) {
    const extra = [e.reason, e.data.field && `field ${e.data.field}`, e.data.device && `device ${e.data.device}`]
      .filter(Boolean).join(', ');
    return `${e.message}${extra ? ` (${extra})` : ''}`;
  }
  return String(e && e.message ? e.message : e);
}

function seconds(ms) {
  if (ms === undefined || ms === null) return '–';
  return ms < 10000 ? `${(ms / 1000).toFixed(1)} s` : `${Math.round(ms / 1000)} s`;
}

let bannerTimer = null;
function showError(text) {
  const b = $('error-banner');
  b.textContent = text;
  b.hidden = false;
  clearTimeout(bannerTimer);
  bannerTimer = setTimeout(() => { b.hidden = true; }, 12000);
}

// Runs a control call; a refusal is shown in words, never silently dropped.
// While this console holds the lock, every changing call carries its key.
async function control(what, method, params = {}) {
  const withKey = state.lock && !method.startsWith('lock.') ? { ...params, lock_key: state.lock.key } : params;
  try {
    const r = await rpc.call(method, withKey);
    $('error-banner').hidden = true;
    return r;
  } catch (e) {
    if (e.code === -32004 && state.lock && !method.startsWith('lock.')) {
      // Our key no longer opens the lock (released elsewhere, daemon restarted).
      setLock(null);
      renderStatus();
    }
    showError(`${what}: ${errorWords(e)}`);
    return undefined;
  }
}

function setLock(lock) {
  state.lock = lock;
  if (lock) localStorage.setItem(LOCK_KEY, JSON.stringify(lock));
  else localStorage.removeItem(LOCK_KEY);
}

async function takeLock() {
  const owner = $('lock-owner').value.trim() || (state.session && state.session.operator) || 'console';
  const r = await control('Could not take the lock', 'lock.acquire', { owner });
  if (r && r.lock_key) setLock({ key: r.lock_key, owner: r.owner || owner });
  await refreshStatus();
}

async function releaseLock() {
  if (!state.lock) return;
  try {
    await rpc.call('lock.release', { lock_key: state.lock.key });
    setLock(null);
  } catch (e) {
    // not_locked: it is gone already; locked: our key is not the lock's.
    if (e.reason === 'not_locked' || e.code === -32004) setLock(null);
    showError(`Could not release the lock: ${errorWords(e)}`);
  }
  await refreshStatus();
}

// --- event log -------------------------------------------------------------

function eventSummary(ev) {
  const parts = [];
  for (const k of ['state', 'subject', 'session_id', 'take_id', 'expression', 'status', 'device', 'reason', 'prompt', 'message', 'count']) {
    if (ev[k] !== undefined && ev[k] !== '' && typeof ev[k] !== 'object') parts.push(k === 'prompt' ? `"${ev[k]}"` : String(ev[k]));
  }
  if (ev.type === 'shot.completed') parts.push(`shot ${ev.shot} ${ev.pattern} ${ev.polarization} (${ev.shots_done ?? '?'}/${ev.shots ?? '?'})`);
  if (ev.type === 'shot.failed') parts.push(`shot ${ev.shot} attempt ${ev.attempt}`);
  if (ev.error && ev.error.message) parts.push(ev.error.message);
  return parts.join(' · ');
}

// Newest first. An event is shown once (live and from events.history it
// has the same seq); one from the history goes where its seq belongs.
// `epoch` counts daemon runs seen by this page: seq restarts with each.
let logEpoch = 0;
function logEvent(ev, fromHistory = false) {
  const list = $('event-log');
  const seq = Number(ev.seq);
  if (ev.type !== 'events.dropped' && Number.isFinite(seq)) {
    if (list.querySelector(`li[data-epoch="${logEpoch}"][data-seq="${seq}"]`)) return;
  }
  const bad = /fail|fault|error|dropped|aborted|interrupted/.test(ev.type) ? 'bad' : '';
  const item = el('li', { class: [bad, fromHistory ? 'history' : ''].filter(Boolean).join(' ') || undefined, dataset: { seq: String(seq), epoch: String(logEpoch) } },
    el('span', { class: 'log-time', text: (ev.time || '').slice(11, 23) }),
    el('span', { class: 'log-type', text: ev.type }),
    el('span', { class: 'log-text', text: eventSummary(ev) }));
  let before = null;
  if (fromHistory) {
    for (const li of list.children) {
      if (Number(li.dataset.epoch) < logEpoch || Number(li.dataset.seq) < seq) { before = li; break; }
    }
  } else {
    before = list.firstChild;
  }
  list.insertBefore(item, before);
  if (Number.isFinite(seq) && ev.type !== 'events.dropped') state.lastSeq = Math.max(state.lastSeq, seq);
  while (list.children.length > LOG_LIMIT) list.lastChild.remove();
}

function logNote(text) {
  $('event-log').prepend(el('li', { class: 'divider', dataset: { seq: String(state.lastSeq + 0.5), epoch: String(logEpoch) }, text }));
}

// Before subscribing: has polarigd restarted since this page last listened?
// (A new run_id: seq began again at 1, so old seqs mean nothing.)
async function checkRun() {
  const r = await rpc.call('events.history', { limit: 1 });
  if (state.runId !== null && r.run_id !== state.runId) {
    logEpoch += 1;
    state.lastSeq = 0;
    logNote('polarigd restarted: the events of its new run are above');
  }
  state.runId = r.run_id;
}

// After subscribing: what happened while this page was not listening (all
// the kept events on a first connect or after events.dropped; those after
// the newest seen on a reconnect). Duplicates of live events are skipped.
async function catchUpEvents(all = false) {
  const params = { limit: LOG_LIMIT };
  const resuming = !all && state.lastSeq > 0;
  if (resuming) params.after_seq = state.lastSeq;
  const r = await rpc.call('events.history', params);
  if (resuming && r.truncated) logNote('some events from while this page was away are no longer kept');
  for (const ev of r.events || []) logEvent(ev, true);
  const n = (r.events || []).length;
  if (n) $('log-note').textContent = `${n} from history`;
  metrics.historyEvents = (r.events || []).length;
}

// --- rendering -------------------------------------------------------------

function renderConnection(kind, detail = {}) {
  const c = $('connection');
  document.body.classList.toggle('offline', kind !== 'connected');
  if (kind === 'connected') {
    c.textContent = 'connected';
    c.className = 'connection ok';
  } else if (kind === 'connecting') {
    c.textContent = detail.attempt ? `reconnecting (attempt ${detail.attempt + 1})` : 'connecting';
    c.className = 'connection warn';
  } else {
    c.textContent = `DISCONNECTED: reconnecting in ${seconds(detail.retryInMs)}`;
    c.className = 'connection bad';
  }
  if (kind !== 'connected' && state.status) {
    // The last state we know, greyed: it may have changed meanwhile.
    $('rig-state').textContent = `${STATE_WORDS[state.status.state] || state.status.state}?`;
    $('rig-state').className = 'rig-state state-unknown';
  }
  renderControls();
}

function renderLock() {
  const held = state.status && state.status.lock;
  const mine = Boolean(held && state.lock);
  const box = $('lock-box');
  box.className = `lock-box ${!held ? 'lock-free' : mine ? 'lock-mine' : 'lock-other'}`;
  $('lock-holder').textContent = !held ? 'not locked'
    : mine ? `LOCKED BY ${held.owner} (this console)` : `LOCKED BY ${held.owner}`;
  box.title = held && !mine ? 'Another client holds the rig lock: changes from here are refused until it is released.' : '';
  const viewer = state.role === 'viewer';
  const offline = !state.connected;
  $('lock-take').disabled = viewer || offline || Boolean(held);
  $('lock-owner').disabled = viewer || offline || Boolean(held);
  $('lock-release').disabled = viewer || offline || !mine;
}

function renderControls() {
  const viewer = state.role === 'viewer';
  const offline = !state.connected;
  // Locked by someone else: the daemon refuses every change from here.
  const lockedOut = Boolean(state.status && state.status.lock && !state.lock);
  renderLock();
  for (const e of document.querySelectorAll('.ctl')) e.disabled = viewer || offline || lockedOut;
  if (viewer || offline || lockedOut) return;
  const st = state.status ? state.status.state : 'idle';
  const session = state.status && state.status.session;
  const running = st === 'capturing' || st === 'holding' || st === 'paused';
  const queueRunning = state.queue && state.queue.running;
  $('session-form').querySelector('button').disabled = Boolean(session);
  $('session-close').disabled = !session || running || queueRunning;
  $('capture-form').querySelector('button').disabled = !session || running || queueRunning;
  $('pause-deferred').disabled = !(running || queueRunning);
  $('pause-immediate').disabled = st !== 'capturing';
  $('resume').disabled = st !== 'paused' && !(state.status && st === 'capturing');
  $('abort').disabled = !(running || queueRunning);
  $('queue-start').disabled = !session || running || queueRunning || !(state.queue && state.queue.items.length);
  $('queue-stop').disabled = !queueRunning;
  $('queue-continue').disabled = st !== 'holding';
  // devices.set is refused while a take runs (docs/protocol.md).
  const manualOff = st === 'capturing';
  for (const e of $('manual').querySelectorAll('.ctl')) e.disabled = manualOff;
  $('manual-led').disabled = manualOff || $('manual-pattern').value !== 'point';
}

function renderStatus() {
  const s = state.status;
  if (!s) return;
  const box = $('rig-state');
  box.textContent = STATE_WORDS[s.state] || s.state.toUpperCase();
  box.className = `rig-state state-${s.state}`;
  // The lock is gone (released elsewhere, or the daemon restarted): so is our key.
  if (!s.lock && state.lock) setLock(null);
  const c = s.counters || {};
  const shown = [
    ['takes complete', c.takes_complete], ['takes failed', c.takes_failed], ['takes aborted', c.takes_aborted],
    ['frames written', c.frames_written], ['frames dropped', c.frames_dropped], ['shots re-shot', c.shots_retaken],
    ['events dropped', c.events_dropped], ['reconstructions waiting', c.reconstructions_waiting],
  ];
  $('counters').replaceChildren(...shown.filter(([, v]) => v !== undefined).map(([k, v]) =>
    el('div', { class: `counter${(k.includes('dropped') || k.includes('failed')) && v > 0 ? ' bad' : ''}` },
      el('span', { class: 'counter-value', text: v }), el('span', { class: 'counter-name', text: k }))));
  if (s.take && (!state.take || state.take.take_id !== s.take.take_id) && s.state === 'capturing') {
    // A take we have not seen start (the page came back mid-take): follow it.
    beginTake({ take_id: s.take.take_id, expression: s.take.expression, shots: s.take.shots, path: null, resumed: true });
  }
  if (state.take && s.take && state.take.take_id === s.take.take_id) renderTakeHead();
  if (s.state !== 'holding' && state.holding) { state.holding = null; renderHold(); }
  if (s.state === 'holding' && s.queue && s.queue.holding && !state.holding) {
    state.holding = s.queue.holding;
    renderHold();
  }
  renderSessionHead();
  // The open session's details missing or of another session (a session.get
  // that failed or raced an event): read them again, at most one at a time.
  if (s.session && (!state.session || state.session.session_id !== s.session.session_id) && !sessionRefreshing && state.connected) {
    refreshSession();
  }
  renderControls();
  if (metrics.consoleReadyMs === null) metrics.consoleReadyMs = performance.now();
}

function renderHold() {
  const h = state.holding;
  $('hold').hidden = !h;
  if (!h) return;
  $('hold-prompt').textContent = h.prompt || `Ready for "${h.expression}"`;
  $('hold-expression').textContent = `next: ${h.expression}${h.protocol ? ` (${h.protocol})` : ''}`;
  renderControls();
}

function renderDevices() {
  const tbody = $('devices').querySelector('tbody');
  tbody.replaceChildren(...state.devices.map((d) => {
    const counters = d.counters || {};
    const keys = ['frames_delivered', 'frames_corrupt', 'recoveries', 'faults_injected', 'buffers_exhausted'];
    const failures = Object.entries(counters).filter(([k, v]) => k.endsWith('_failures') && v > 0);
    const facts = keys.filter((k) => counters[k]).map((k) => `${k.replace(/_/g, ' ')} ${counters[k]}`)
      .concat(failures.map(([k, v]) => `${k.replace(/_/g, ' ')} ${v}`));
    let wrong = '';
    if (d.state !== 'ok') wrong = state.deviceFaults[d.id] || (d.state === 'disconnected' ? 'not connected' : 'in fault');
    const armed = d.info && d.info.faults_armed && Object.keys(d.info.faults_armed).length
      ? `armed: ${Object.entries(d.info.faults_armed).map(([f, n]) => (n === true ? f : `${f}×${n}`)).join(', ')}` : '';
    return el('tr', { class: `dev-${d.state}` },
      el('td', { class: 'dev-id', text: d.id }),
      el('td', { text: `${d.kind} (${d.backend})` }),
      el('td', { class: 'dev-state', text: d.state }),
      el('td', { text: [wrong, armed].filter(Boolean).join(' · ') }),
      el('td', { class: 'dev-counters', text: facts.join(', ') }));
  }));
  for (const [id, kind] of [['manual-light', 'light'], ['manual-polarizer', 'polarizer']]) {
    const sel = $(id);
    const ids = state.devices.filter((d) => d.kind === kind).map((d) => d.id);
    if ([...sel.options].map((o) => o.value).join() !== ids.join()) {
      const keep = sel.value;
      sel.replaceChildren(...ids.map((d) => el('option', { value: d, text: d })));
      if (ids.includes(keep)) sel.value = keep;
    }
  }
  // No max on the LED number: the daemon names a wrong one (unknown_pattern).
  const simDevice = $('sim-device');
  const current = simDevice.value;
  const simDevices = state.devices.filter((d) => d.backend === 'sim');
  if (simDevice.options.length !== simDevices.length) {
    simDevice.replaceChildren(...simDevices.map((d) => el('option', { value: d.id, text: `${d.id} (${d.kind})` })));
    if (current) simDevice.value = current;
    renderSimFaults();
  }
}

// docs/faults.md "Sim faults": what each kind takes.
const SIM_FAULTS = {
  camera: ['drop_frame', 'corrupt_frame', 'timeout', 'slow', 'disconnect', 'outage', 'reconnect', 'clear'],
  light: ['timeout', 'slow', 'disconnect', 'outage', 'reconnect', 'clear'],
  polarizer: ['stuck', 'slow', 'timeout', 'disconnect', 'outage', 'reconnect', 'clear'],
  trigger: ['timeout', 'drop_pulse', 'disconnect', 'outage', 'reconnect', 'clear'],
};

function renderSimFaults() {
  const d = state.devices.find((x) => x.id === $('sim-device').value);
  const faults = SIM_FAULTS[d ? d.kind : 'camera'] || [];
  $('sim-fault').replaceChildren(...faults.map((f) => el('option', { value: f, text: f })));
}

function renderProtocols() {
  const protocols = (state.info && state.info.protocols) || [];
  for (const id of ['capture-protocol', 'queue-protocol']) {
    const sel = $(id);
    const keep = sel.value;
    sel.replaceChildren(...protocols.map((p) => el('option', { value: p, text: p })));
    sel.value = protocols.includes(keep) ? keep : state.info.default_protocol || protocols[0] || '';
  }
  const cams = cameras();
  const sc = $('strip-camera');
  sc.replaceChildren(...cams.map((c) => el('option', { value: c, text: c })));
  if (!state.stripCamera || !cams.includes(state.stripCamera)) state.stripCamera = cams[0] || null;
  sc.value = state.stripCamera || '';
}

function cameras() {
  return ((state.info && state.info.devices) || []).filter((d) => d.kind === 'camera').map((d) => d.id);
}

function renderSessionHead() {
  const s = state.status && state.status.session;
  const box = $('session-current');
  $('session-form').hidden = Boolean(s);
  $('session-close').hidden = !s;
  if (!s) {
    box.replaceChildren(el('div', { class: 'big-text', text: 'No session open' }));
    $('session-takes').replaceChildren();
    return;
  }
  const m = state.session && state.session.session_id === s.session_id ? state.session : null;
  box.replaceChildren(...[
    el('div', { class: 'big-text', text: s.subject }),
    el('div', { text: `session ${s.session_id}` }),
    m && m.operator ? el('div', { text: `operator ${m.operator}` }) : null,
    m && m.notes ? el('div', { text: `notes: ${m.notes}` }) : null].filter(Boolean));
  if (m) renderTakeList($('session-takes'), m.takes || [], m);
}

function renderTakeList(list, takes, session) {
  list.replaceChildren(...takes.map((t) => el('li', { class: `take-${t.status}` },
    el('button', {
      type: 'button', class: 'linkish',
      onclick: () => { selectBrowseSession(session.session_id, t.take_id); },
    }, `${t.take_id}`),
    ` ${t.status}`, t.error && t.error.message ? ` · ${t.error.message}` : '')));
}

// --- the take strip --------------------------------------------------------

function beginTake(ev) {
  state.take = {
    take_id: ev.take_id,
    expression: ev.expression,
    protocol: ev.protocol,
    shots: ev.shots || 15,
    planned_ms: ev.planned_duration_ms,
    path: ev.path,
    startedAt: performance.now(),
    shotsDone: 0,
    lastShotAt: null,
    status: 'capturing',
    cells: new Map(),
    shotEvents: new Map(),
  };
  const strip = $('strip');
  strip.replaceChildren();
  for (let i = 0; i < state.take.shots; i += 1) {
    const cell = el('li', { class: 'shot pending', dataset: { shot: i } },
      el('div', { class: 'shot-index', text: String(i).padStart(2, '0') }),
      el('div', { class: 'shot-thumb' }),
      el('div', { class: 'shot-label', text: '' }),
      el('canvas', { class: 'shot-hist', width: 128, height: 36 }),
      el('div', { class: 'shot-sat', text: '' }));
    state.take.cells.set(i, cell);
    strip.append(cell);
  }
  renderTakeHead();
  if (ev.path) labelCellsFromManifest(state.take);
  else if (ev.resumed) followResumedTake(state.take);
}

// Labels every cell with its pattern before its shot comes (take.json has
// the protocol's shots from the take's start).
async function labelCellsFromManifest(take) {
  try {
    const manifest = await fetchJson(`${take.path}/take.json`);
    if (state.take !== take) return;
    (manifest.protocol && manifest.protocol.shots || []).forEach((s, i) => {
      const cell = take.cells.get(i);
      if (cell && !cell.classList.contains('done')) cell.querySelector('.shot-label').textContent = `${s.pattern} ${s.polarization}`;
    });
    return manifest;
  } catch {
    return null; // labels come with the shots anyway
  }
}

// The page came back during a take: find its directory and show the shots
// already stored from its take.json.
async function followResumedTake(take) {
  const s = state.status && state.status.session;
  if (!s) return;
  take.path = `${s.path}/takes/${take.take_id}`;
  const manifest = await labelCellsFromManifest(take);
  if (!manifest || state.take !== take) return;
  for (const shot of manifest.shots || []) {
    if (shot.superseded) continue;
    fillShot(take, {
      take_id: take.take_id, shot: shot.index, pattern: shot.pattern, polarization: shot.polarization,
      frames: shot.frames.map((f) => ({ camera: f.camera, file: `${take.path}/${f.file}` })),
    }, null);
  }
}

// A page opened after a take (a viewer arriving, a reconnect) shows that
// take's shots from its take.json.
function showEndedTakeInStrip(manifest, path) {
  const shots = (manifest.protocol && manifest.protocol.shots) || [];
  beginTake({ take_id: manifest.take_id, expression: manifest.expression, shots: shots.length, path: null });
  const take = state.take;
  take.path = path;
  take.status = manifest.status;
  shots.forEach((sh, i) => { const c = take.cells.get(i); if (c) c.querySelector('.shot-label').textContent = `${sh.pattern} ${sh.polarization}`; });
  for (const shot of manifest.shots || []) {
    if (shot.superseded) continue;
    take.shotsDone += 1;
    fillShot(take, {
      take_id: take.take_id, shot: shot.index, pattern: shot.pattern, polarization: shot.polarization,
      frames: shot.frames.map((f) => ({ camera: f.camera, file: `${path}/${f.file}` })),
    }, null);
  }
  renderTakeHead();
}

function renderTakeHead() {
  const t = state.take;
  if (!t) return;
  const word = t.status === 'capturing' ? 'Capturing' : `Take ${t.status}`;
  $('take-title').textContent = `${word}: ${t.take_id}${t.expression ? ` (${t.expression})` : ''}`;
  $('take-title').className = `take-title take-${t.status}`;
  const live = state.status && state.status.take && state.status.take.take_id === t.take_id ? state.status.take.shot : 0;
  const done = Math.max(t.shotsDone, live || 0);
  $('take-progress').textContent = `${done} / ${t.shots} shots`;
  if (t.status !== 'capturing') {
    $('take-eta').textContent = '';
    return;
  }
  // Time left: the plan's remainder until two shots are in, then the pace so far.
  const elapsed = performance.now() - t.startedAt;
  let left;
  if (done >= 2 && t.lastShotAt) left = ((t.lastShotAt - t.startedAt) / done) * (t.shots - done);
  else if (t.planned_ms) left = Math.max(0, t.planned_ms - elapsed);
  $('take-eta').textContent = left === undefined ? '' : `about ${seconds(left)} left`;
}

function fillShot(take, ev, arrivedAt) {
  const cell = take.cells.get(ev.shot);
  if (!cell) return;
  take.shotEvents.set(ev.shot, ev);
  cell.classList.remove('pending', 'retry');
  cell.classList.add('done');
  cell.querySelector('.shot-label').textContent = `${ev.pattern} ${ev.polarization}`;
  showShotImage(take, cell, ev, arrivedAt);
}

async function showShotImage(take, cell, ev, arrivedAt) {
  const frame = (ev.frames || []).find((f) => f.camera === state.stripCamera) || (ev.frames || [])[0];
  if (!frame) return;
  const url = previewUrl(frame.file);
  if (!url) return;
  try {
    const img = await loadImage(url);
    if (state.take !== take) return;
    img.alt = `shot ${ev.shot} ${ev.pattern} ${ev.polarization} ${frame.camera}`;
    img.className = 'thumb';
    cell.querySelector('.shot-thumb').replaceChildren(img);
    if (arrivedAt !== null) {
      requestAnimationFrame(() => {
        metrics.thumbnails.push({ take_id: ev.take_id, shot: ev.shot, eventToScreenMs: performance.now() - arrivedAt });
      });
    }
    const stats = typeof ev.saturated_fraction === 'number'
      ? { ...analyse(img), saturatedFraction: ev.saturated_fraction } : analyse(img);
    drawHistogram(cell.querySelector('.shot-hist'), stats);
    const sat = cell.querySelector('.shot-sat');
    sat.textContent = `saturated ${percent(stats.saturatedFraction)}`;
    sat.title = 'fraction of the preview at full scale (255)';
    sat.classList.toggle('bad', stats.saturatedFraction > 0.01);
  } catch (e) {
    cell.querySelector('.shot-thumb').replaceChildren(el('div', { class: 'thumb-missing', text: 'no preview' }));
    cell.title = e.message;
  }
}

function redrawStrip() {
  const t = state.take;
  if (!t) return;
  for (const [shot, ev] of t.shotEvents) showShotImage(t, t.cells.get(shot), ev, null);
}

// --- QC and previews ---------------------------------------------------------

function verdictOf(qc) {
  if (!qc) return { kind: 'none', words: 'No QC for this take (not reconstructed)' };
  if (qc.state === 'pending') return { kind: 'pending', words: 'QC: reconstructing…' };
  if (qc.state === 'failed') return { kind: 'bad', words: `QC failed: ${qc.message || qc.reason}` };
  if (qc.state === 'skipped') return { kind: 'warn', words: `QC skipped (${qc.reason}); run polarig reconstruct on the take` };
  if (qc.retake_advised) return { kind: 'bad', words: 'RETAKE ADVISED' };
  return { kind: 'ok', words: 'QC OK: no retake needed' };
}

// capture.wait's qc has cameras.<id>.motion_score; the reconstruction.completed
// event carries the camera's full metrics, with motion.score.
function motionOf(m) {
  const v = m.motion_score ?? (m.motion && m.motion.score);
  return v === undefined || v === null ? '–' : Number(v).toFixed(3);
}

function renderQc() {
  const t = state.lastTake;
  if (!t) return;
  const v = t.status === 'complete' ? verdictOf(t.qc)
    : { kind: 'bad', words: `Take ${t.status}${t.error && t.error.message ? `: ${t.error.message}` : ''}` };
  const box = $('qc-verdict');
  box.textContent = `${t.take_id}: ${v.words}`;
  box.className = `qc-verdict qc-${v.kind}`;
  const reasons = (t.qc && t.qc.reasons) || [];
  const advice = [];
  if (t.status === 'complete' && t.qc && t.qc.retake_advised) advice.push(`Capture "${t.expression}" again.`);
  if (t.status === 'failed' || t.status === 'interrupted') advice.push(`Nothing usable: capture "${t.expression}" again.`);
  $('qc-reasons').replaceChildren(...reasons.map((r) => el('li', { text: r })), ...advice.map((a) => el('li', { class: 'advice', text: a })));
  const cams = (t.qc && t.qc.cameras) || {};
  $('qc-metrics').replaceChildren(...Object.entries(cams).map(([id, m]) => el('div', { class: 'qc-cam' },
    el('strong', { text: id }),
    ` valid ${percent(m.valid_fraction)} · saturated ${percent(m.saturated_fraction)} · motion ${motionOf(m)}`)));
  renderPreviews($('qc-previews'), t.path, t.qc && t.qc.state === 'done' ? Object.keys(cams) : [], t.geometry);
}

// The reconstruction's pictures of a take (docs/reconstruction.md "Outputs";
// recon/geometry/<camera>/preview.png when the take had geometry). A picture
// that is not there is left out.
// `geometry` is reconstruction.completed's geometry part when the event was
// seen ({outputs: {<camera>: {dir, mesh, ...}}} or {skipped}); without it
// (a take read from disk) the mesh preview is looked for at its place.
function renderPreviews(box, takePath, cams, geometry) {
  const items = [];
  for (const cam of cams) {
    for (const [file, label] of [['normal_diffuse.png', 'normals'], ['albedo_diffuse.png', 'albedo'], ['contact_sheet.png', 'contact sheet']]) {
      items.push({ path: `${takePath}/recon/${cam}/${file}`, label: `${cam} ${label}` });
    }
  }
  const meshDirs = geometry === undefined
    ? cams.map((cam) => [cam, `${takePath}/recon/geometry/${cam}`])
    : Object.entries((geometry && geometry.outputs) || {}).map(([cam, o]) => [cam, o.dir || `${takePath}/recon/geometry/${cam}`]);
  for (const [cam, dir] of meshDirs) {
    items.push({ path: `${dir}/preview.png`, label: `${cam} mesh`, mesh: `${dir}/mesh.ply` });
  }
  const figures = items.map((it) => {
    const url = filesUrl(it.path);
    const fig = el('figure', { class: 'preview' },
      el('img', { src: url, alt: it.label, loading: 'lazy', onerror: () => fig.remove() }),
      el('figcaption', {}, it.label, it.mesh ? [' · ', el('a', { href: filesUrl(it.mesh), download: '' }, 'mesh.ply'), ' ',
        el('button', { type: 'button', class: 'small mesh-3d', onclick: (e) => open3d(fig, it.mesh, e.target) }, '3D view')] : []));
    return fig;
  });
  // The maps succeeded and the geometry did not: say so in words.
  const geometryError = geometry && geometry.error
    ? el('div', { class: 'bad geometry-error', text: `No geometry: ${geometry.error}${geometry.reason ? ` (${geometry.reason})` : ''}` }) : null;
  box.replaceChildren(...figures, ...(geometryError ? [geometryError] : []));
}

// Loads mesh.ply and shows it turnable in the figure (console/mesh.js); the
// file is fetched only when asked (a face is a few MB).
async function open3d(fig, meshPath, button) {
  button.disabled = true;
  const status = el('div', { class: 'mesh-status', text: 'loading mesh.ply…' });
  fig.append(status);
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), 60000);
  try {
    const r = await fetch(filesUrl(meshPath), { headers: { Authorization: `Bearer ${state.token}` }, signal: ctl.signal });
    if (!r.ok) throw new Error(`mesh.ply: HTTP ${r.status}`);
    const { parsePly, showMesh } = await import('./mesh.js');
    const mesh = parsePly(await r.arrayBuffer());
    const canvas = el('canvas', { class: 'mesh-view', width: 480, height: 400, title: 'drag to turn, wheel to zoom' });
    fig.querySelector('img').replaceWith(canvas);
    const view = showMesh(canvas, mesh);
    canvas.dataset.vertices = String(mesh.vertices);
    canvas.dataset.triangles = String(mesh.indices.length / 3);
    canvas.dataset.lit = view.litFraction().toFixed(3);
    status.textContent = `${mesh.vertices.toLocaleString()} vertices · ${(mesh.indices.length / 3).toLocaleString()} triangles · drag to turn`;
  } catch (e) {
    status.textContent = `3D view unavailable: ${e.name === 'AbortError' ? 'mesh.ply took over 60 s' : e.message}`;
    status.classList.add('bad');
    button.disabled = false;
  } finally {
    clearTimeout(timer);
  }
}

// --- take browser ------------------------------------------------------------

async function refreshBrowserSessions() {
  try {
    const r = await rpc.call('session.list', {});
    const sel = $('browse-session');
    const sessions = r.sessions.slice().reverse();
    sel.replaceChildren(...sessions.map((s) => el('option', { value: s.session_id, text: `${s.subject} · ${s.session_id}${s.closed ? '' : ' (open)'} · ${s.takes} takes` })));
    if (!state.browseSession && sessions.length) state.browseSession = sessions[0].session_id;
    if (state.browseSession) {
      sel.value = state.browseSession;
      await browseSession(state.browseSession);
    }
  } catch (e) {
    $('browse-detail').textContent = `Sessions could not be listed: ${errorWords(e)}`;
  }
}

async function browseSession(sessionId, takeId = null) {
  const r = await rpc.call('session.get', { session_id: sessionId });
  if (state.browseSession !== sessionId) return;
  const list = $('browse-takes');
  list.replaceChildren(...(r.takes || []).map((t) => el('li', { class: `take-${t.status}` },
    el('button', { type: 'button', class: 'linkish', onclick: () => showTake(r, t) }, t.take_id), ` ${t.status}`)));
  if (takeId) {
    const t = (r.takes || []).find((x) => x.take_id === takeId);
    if (t) showTake(r, t);
  }
}

async function selectBrowseSession(sessionId, takeId) {
  state.browseSession = sessionId;
  $('browse-session').value = sessionId;
  try {
    await browseSession(sessionId, takeId);
  } catch (e) {
    $('browse-detail').textContent = errorWords(e);
  }
}

async function showTake(session, entry) {
  const box = $('browse-detail');
  box.replaceChildren(el('div', { text: `Loading ${entry.take_id}…` }));
  try {
    const m = await fetchJson(`${entry.path}/take.json`);
    const v = m.status === 'complete' ? verdictOf(m.qc) : { kind: 'bad', words: m.status };
    const strip = el('ol', { class: 'strip small' });
    const shots = (m.shots || []).filter((s) => !s.superseded).sort((a, b) => a.index - b.index);
    for (const s of shots) {
      const f = s.frames.find((x) => x.camera === state.stripCamera) || s.frames[0];
      strip.append(el('li', { class: 'shot done' },
        el('div', { class: 'shot-index', text: String(s.index).padStart(2, '0') }),
        f ? el('img', { class: 'thumb', loading: 'lazy', alt: `shot ${s.index}`, src: previewUrl(`${entry.path}/${f.file}`, 160) }) : null,
        el('div', { class: 'shot-label', text: `${s.pattern} ${s.polarization}` })));
    }
    const previews = el('div', { class: 'previews' });
    const cams = m.qc && m.qc.cameras ? Object.keys(m.qc.cameras) : (m.cameras || []).map((c) => c.id);
    renderPreviews(previews, entry.path, m.status === 'complete' ? cams : []);
    const timing = m.timing || {};
    box.replaceChildren(...[
      el('h3', { text: `${m.take_id} · ${m.expression} · ${m.protocol && m.protocol.name}` }),
      el('div', { class: `qc-verdict qc-${v.kind}`, text: v.words }),
      (m.qc && m.qc.reasons && m.qc.reasons.length) ? el('ul', { class: 'qc-reasons' }, m.qc.reasons.map((r) => el('li', { text: r }))) : null,
      m.error ? el('div', { class: 'bad', text: `${m.error.reason}: ${m.error.message}` }) : null,
      el('div', { text: `${shots.length} shots · started ${m.started_at || '?'} · ${timing.actual_duration_ms !== undefined ? seconds(timing.actual_duration_ms) : ''} · re-shot ${timing.shots_retaken ?? 0}` }),
      strip, previews].filter(Boolean));
  } catch (e) {
    box.replaceChildren(el('div', { class: 'bad', text: `${entry.take_id}: ${errorWords(e)}` }));
  }
}

// --- refreshing from the daemon ---------------------------------------------------

async function refreshStatus() {
  try {
    state.status = await rpc.call('rig.status');
    renderStatus();
  } catch {
    // shown by the connection state; the next poll tries again
  }
}

async function refreshDevices() {
  try {
    state.devices = (await rpc.call('devices.list')).devices;
    renderDevices();
  } catch { /* next poll */ }
}

async function refreshQueue() {
  try {
    state.queue = await rpc.call('queue.list');
    const q = state.queue;
    $('queue-running').textContent = q.running ? 'running' : 'stopped';
    $('queue-running').className = `badge ${q.running ? 'ok' : ''}`;
    const cur = q.current ? [el('li', { class: 'current' }, `${q.current.state === 'holding' ? 'holding' : 'now'}: ${q.current.expression}`, q.current.prompt ? ` · "${q.current.prompt}"` : '')] : [];
    $('queue-items').replaceChildren(...cur, ...q.items.map((it) => el('li', {},
      el('span', { text: `${it.expression} · ${it.protocol}${it.hold ? ' · hold' : ''}${it.prompt ? ` · "${it.prompt}"` : ''}` }),
      el('button', { type: 'button', class: 'ctl small', onclick: () => control('Could not remove the item', 'queue.remove', { item_id: it.item_id }) }, 'remove'))));
    renderControls();
  } catch { /* next event */ }
}

let sessionRefreshing = false;
async function refreshSession() {
  const s = state.status && state.status.session;
  if (!s) {
    state.session = null;
  } else {
    sessionRefreshing = true;
    try {
      state.session = await rpc.call('session.get', {});
    } catch {
      state.session = null; // the status poll asks again (renderStatus)
    } finally {
      sessionRefreshing = false;
    }
  }
  renderSessionHead();
}

// The newest take of the open session, for the QC panel after a reconnect.
async function refreshLastTake() {
  const takes = state.session && state.session.takes;
  if (!takes || !takes.length) return;
  const t = takes[takes.length - 1];
  if (t.status === 'capturing') return;
  try {
    const m = await fetchJson(`${t.path}/take.json`);
    state.lastTake = { take_id: m.take_id, expression: m.expression, status: m.status, path: t.path, qc: m.qc, error: m.error };
    renderQc();
    if (!state.take) showEndedTakeInStrip(m, t.path);
  } catch { /* not readable now */ }
}

async function refreshAll() {
  await refreshStatus();
  await Promise.all([refreshDevices(), refreshQueue(), refreshSession()]);
  renderStatus();
  if (!state.lastTake) await refreshLastTake();
  refreshBrowserSessions();
}

// --- events ---------------------------------------------------------------------

function onEvent(ev) {
  metrics.eventsReceived += 1;
  const arrivedAt = performance.now();
  logEvent(ev);
  switch (ev.type) {
    case 'state.changed':
      if (state.status) { state.status.state = ev.state; renderStatus(); }
      refreshStatus();
      break;
    case 'session.opened':
    case 'session.closed':
      refreshStatus().then(refreshSession).then(() => {
        if (ev.type === 'session.opened') state.browseSession = ev.session_id;
        refreshBrowserSessions();
      });
      break;
    case 'take.started':
      beginTake(ev);
      refreshSession();
      break;
    case 'shot.completed':
      if (state.take && state.take.take_id === ev.take_id) {
        state.take.shotsDone = ev.shots_done || state.take.shotsDone + 1;
        state.take.lastShotAt = arrivedAt;
        fillShot(state.take, ev, arrivedAt);
        renderTakeHead();
      }
      break;
    case 'shot.failed':
      if (state.take && state.take.take_id === ev.take_id) {
        const cell = state.take.cells.get(ev.shot);
        if (cell && !cell.classList.contains('done')) {
          // `cancelled`: the take stopped before this shot's frames came.
          const cancelled = ev.reason === 'cancelled';
          cell.classList.toggle('retry', !cancelled);
          cell.querySelector('.shot-sat').textContent = cancelled ? 'not taken' : `re-shooting: ${ev.reason}`;
          cell.title = ev.message || '';
        }
      }
      break;
    case 'take.completed':
    case 'take.failed':
    case 'take.aborted':
    case 'take.interrupted':
      if (state.take && state.take.take_id === ev.take_id) {
        state.take.status = ev.status;
        renderTakeHead();
      }
      state.lastTake = {
        take_id: ev.take_id, status: ev.status, path: ev.path, qc: ev.qc, error: ev.error,
        expression: state.take && state.take.take_id === ev.take_id ? state.take.expression : ev.take_id.replace(/^\d+-/, ''),
      };
      renderQc();
      refreshSession();
      refreshBrowserSessions();
      break;
    case 'reconstruction.completed':
    case 'reconstruction.failed':
      if (state.lastTake && state.lastTake.take_id === ev.take_id && state.lastTake.path === ev.path) {
        state.lastTake.qc = ev.type === 'reconstruction.completed'
          ? { state: 'done', ...ev.metrics, seconds: ev.seconds }
          : { state: 'failed', reason: ev.reason, message: ev.message };
        state.lastTake.geometry = ev.geometry === undefined ? null : ev.geometry;
        renderQc();
      }
      break;
    case 'device.fault':
      state.deviceFaults[ev.device] = ev.message || ev.reason;
      refreshDevices();
      break;
    case 'device.recovered':
      delete state.deviceFaults[ev.device];
      refreshDevices();
      break;
    case 'queue.holding':
      state.holding = ev;
      renderHold();
      refreshQueue();
      break;
    case 'queue.changed':
      if (ev.reason === 'start_failed' && ev.error) showError(`A queue item could not start: ${ev.error.message}`);
      if (ev.reason === 'continued' || ev.reason === 'stopped') { state.holding = null; renderHold(); }
      refreshQueue();
      break;
    case 'lock.changed':
      if (!ev.locked && state.lock) setLock(null);
      refreshStatus();
      break;
    case 'events.dropped':
      refreshAll();
      catchUpEvents(true).catch(() => {});
      break;
    default:
      break;
  }
}

// --- start-up, login --------------------------------------------------------------

async function onReady(login) {
  state.connected = true;
  state.role = login.role || 'operator';
  $('role').textContent = state.role === 'viewer' ? 'VIEWER · read only' : state.role.toUpperCase();
  $('role').className = `role role-${state.role}`;
  document.body.classList.toggle('viewer', state.role === 'viewer');
  let history = true;
  try {
    await checkRun();
  } catch (e) {
    history = false; // an older polarigd without events.history
    $('log-note').textContent = `no history: ${errorWords(e)}`;
  }
  await rpc.call('events.subscribe', {});
  state.info = await rpc.call('rig.info');
  if (history) await catchUpEvents().catch((e) => { $('log-note').textContent = `no history: ${errorWords(e)}`; });
  $('rig-name').textContent = `${state.info.name} · polarigd ${state.info.version}${state.info.sim ? ' · simulated' : ''}`;
  $('sim-form').hidden = !state.info.sim;
  renderProtocols();
  await refreshAll();
  clearInterval(statusTimer);
  clearInterval(devicesTimer);
  statusTimer = setInterval(() => { if (state.connected) { refreshStatus(); renderTakeHead(); } }, STATUS_POLL_MS);
  devicesTimer = setInterval(() => { if (state.connected) refreshDevices(); }, DEVICES_POLL_MS);
}

const REASON_WORDS = {
  bad_token: 'That token was not accepted. Check it against the rig\'s tokens file.',
  login_required: 'The daemon asks for a token before anything else.',
};

function showLogin(reason) {
  $('app').hidden = true;
  $('login').hidden = false;
  $('login-reason').textContent = reason || '';
  $('login-token').value = '';
  $('login-token').focus();
}

function logout(reason) {
  if (rpc) rpc.stop();
  rpc = null;
  state.connected = false;
  clearInterval(statusTimer);
  clearInterval(devicesTimer);
  sessionStorage.removeItem(TOKEN_KEY);
  setFilesCookie(null);
  state.token = null;
  showLogin(reason);
}

function startConsole(token) {
  state.token = token;
  setFilesCookie(token);
  $('login').hidden = true;
  $('app').hidden = false;
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  rpc = new Rpc({
    url: `${scheme}://${location.host}/rpc`,
    token,
    onEvent,
    onReady: async (login) => {
      sessionStorage.setItem(TOKEN_KEY, token);
      try {
        await onReady(login);
      } catch (e) {
        showError(`Could not read the rig's state: ${errorWords(e)}`);
      }
    },
    onState: (kind, detail) => {
      if (kind !== 'connected') state.connected = false;
      renderConnection(kind, detail);
    },
    onAuthFailed: (e) => logout(`${REASON_WORDS[e.reason] || e.message} (${e.reason || e.code})`),
  });
  rpc.start();
}

function wireControls() {
  $('login-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const token = $('login-token').value.trim();
    if (!token) return;
    startConsole(token);
  });
  $('logout').addEventListener('click', () => logout('Logged out.'));
  $('session-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const params = { subject: $('session-subject').value.trim() };
    if ($('session-operator').value.trim()) params.operator = $('session-operator').value.trim();
    if ($('session-notes').value.trim()) params.notes = $('session-notes').value.trim();
    control('Could not open the session', 'session.open', params);
  });
  $('session-close').addEventListener('click', () => control('Could not close the session', 'session.close'));
  $('capture-form').addEventListener('submit', (e) => {
    e.preventDefault();
    control('Could not start the capture', 'capture.start', { expression: $('capture-expression').value.trim(), protocol: $('capture-protocol').value });
  });
  $('pause-deferred').addEventListener('click', () => control('Could not pause', 'capture.pause', { mode: 'deferred' }));
  $('pause-immediate').addEventListener('click', () => control('Could not pause', 'capture.pause', { mode: 'immediate' }));
  $('resume').addEventListener('click', () => control('Could not resume', 'capture.resume'));
  $('abort').addEventListener('click', () => control('Could not abort', 'capture.abort'));
  $('queue-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const item = { expression: $('queue-expression').value.trim(), protocol: $('queue-protocol').value, hold: $('queue-hold').checked };
    if ($('queue-prompt').value.trim()) item.prompt = $('queue-prompt').value.trim();
    control('Could not add to the queue', 'queue.add', { items: [item] }).then((r) => {
      if (r) { $('queue-expression').value = ''; $('queue-prompt').value = ''; $('queue-hold').checked = false; }
    });
  });
  $('queue-start').addEventListener('click', () => control('Could not start the queue', 'queue.start'));
  $('queue-stop').addEventListener('click', () => control('Could not stop the queue', 'queue.stop'));
  $('queue-clear').addEventListener('click', () => control('Could not clear the queue', 'queue.clear'));
  $('queue-continue').addEventListener('click', () => control('Could not continue', 'queue.continue'));
  $('lock-take').addEventListener('click', takeLock);
  $('lock-release').addEventListener('click', releaseLock);
  $('manual-pattern').addEventListener('change', renderControls);
  $('manual-light-form').addEventListener('submit', async (e) => {
    e.preventDefault();
    const p = $('manual-pattern').value;
    const pattern = p === 'point' ? `point:${Number($('manual-led').value || 0)}` : p;
    const id = $('manual-light').value;
    const r = await control(`Could not set ${id}`, 'devices.set', { id, pattern });
    if (r) $('manual-result').textContent = `${r.id}: ${r.pattern} (set ${new Date().toLocaleTimeString()})`;
  });
  $('manual-polarizer-form').addEventListener('submit', async (e) => {
    e.preventDefault();
    const id = $('manual-polarizer').value;
    const r = await control(`Could not set ${id}`, 'devices.set', { id, state: $('manual-polarizer-state').value });
    if (r) $('manual-result').textContent = `${r.id}: ${r.state} (set ${new Date().toLocaleTimeString()})`;
  });
  $('sim-device').addEventListener('change', renderSimFaults);
  $('sim-form').addEventListener('submit', (e) => {
    e.preventDefault();
    control('Could not inject the fault', 'sim.fault', { device: $('sim-device').value, fault: $('sim-fault').value, count: Number($('sim-count').value || 1) })
      .then(() => refreshDevices());
  });
  $('strip-camera').addEventListener('change', () => { state.stripCamera = $('strip-camera').value; redrawStrip(); });
  $('browse-session').addEventListener('change', () => selectBrowseSession($('browse-session').value, null));
}

wireControls();
const saved = sessionStorage.getItem(TOKEN_KEY);
if (saved) startConsole(saved);
else showLogin('');
