// A small viewer of the reconstruction's mesh.ply (docs/session-format.md
// "recon/geometry/"): binary little-endian PLY, vertices with float x y z,
// float nx ny nz and uchar red green blue, faces `list uchar int`. WebGL 1,
// one draw call, a light at the eye; drag to turn, wheel to zoom.

const TYPE_BYTES = {
  char: 1, uchar: 1, int8: 1, uint8: 1, short: 2, ushort: 2, int16: 2, uint16: 2,
  int: 4, uint: 4, int32: 4, uint32: 4, float: 4, float32: 4, double: 8, float64: 8,
};

function reader(view, type) {
  switch (type) {
    case 'char': case 'int8': return (o) => view.getInt8(o);
    case 'uchar': case 'uint8': return (o) => view.getUint8(o);
    case 'short': case 'int16': return (o) => view.getInt16(o, true);
    case 'ushort': case 'uint16': return (o) => view.getUint16(o, true);
    case 'int': case 'int32': return (o) => view.getInt32(o, true);
    case 'uint': case 'uint32': return (o) => view.getUint32(o, true);
    case 'float': case 'float32': return (o) => view.getFloat32(o, true);
    case 'double': case 'float64': return (o) => view.getFloat64(o, true);
    default: return null;
  }
}

// Parses the header and the two elements; throws an Error naming what is
// not understood (another format, a missing property, a truncated file).
export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const probe = new TextDecoder('latin1').decode(bytes.subarray(0, Math.min(bytes.length, 4096)));
  const end = probe.indexOf('end_header\n');
  if (!probe.startsWith('ply\n') || end < 0) throw new Error('not a PLY file (no "ply" / "end_header")');
  const lines = probe.slice(0, end).split('\n').map((l) => l.trim()).filter(Boolean);
  if (!lines.includes('format binary_little_endian 1.0')) throw new Error('only binary_little_endian PLY is shown');
  const elements = [];
  for (const line of lines) {
    const w = line.split(/\s+/);
    if (w[0] === 'element') elements.push({ name: w[1], count: Number(w[2]), props: [] });
    else if (w[0] === 'property' && elements.length) {
      const props = elements[elements.length - 1].props;
      if (w[1] === 'list') props.push({ list: true, countType: w[2], type: w[3], name: w[4] });
      else props.push({ type: w[1], name: w[2] });
    }
  }
  const vertex = elements.find((e) => e.name === 'vertex');
  const face = elements.find((e) => e.name === 'face');
  if (!vertex || !face) throw new Error('the PLY has no vertex or no face element');
  const view = new DataView(buffer);
  let offset = end + 'end_header\n'.length;

  const out = {
    vertices: vertex.count,
    faces: face.count,
    positions: new Float32Array(vertex.count * 3),
    normals: new Float32Array(vertex.count * 3),
    colors: new Uint8Array(vertex.count * 3),
    indices: null,
  };
  for (const el of elements) {
    if (el === vertex) {
      let stride = 0;
      const at = {};
      for (const p of el.props) {
        if (p.list || !TYPE_BYTES[p.type]) throw new Error(`vertex property ${p.name}: ${p.type} is not supported`);
        at[p.name] = { offset: stride, read: reader(view, p.type) };
        stride += TYPE_BYTES[p.type];
      }
      for (const k of ['x', 'y', 'z']) if (!at[k]) throw new Error(`the PLY's vertices have no ${k}`);
      if (offset + stride * el.count > buffer.byteLength) throw new Error('the PLY is truncated (vertices)');
      const hasN = at.nx && at.ny && at.nz;
      const hasC = at.red && at.green && at.blue;
      for (let i = 0; i < el.count; i += 1, offset += stride) {
        out.positions[3 * i] = at.x.read(offset + at.x.offset);
        out.positions[3 * i + 1] = at.y.read(offset + at.y.offset);
        out.positions[3 * i + 2] = at.z.read(offset + at.z.offset);
        if (hasN) {
          out.normals[3 * i] = at.nx.read(offset + at.nx.offset);
          out.normals[3 * i + 1] = at.ny.read(offset + at.ny.offset);
          out.normals[3 * i + 2] = at.nz.read(offset + at.nz.offset);
        }
        const grey = 200;
        out.colors[3 * i] = hasC ? at.red.read(offset + at.red.offset) : grey;
        out.colors[3 * i + 1] = hasC ? at.green.read(offset + at.green.offset) : grey;
        out.colors[3 * i + 2] = hasC ? at.blue.read(offset + at.blue.offset) : grey;
      }
    } else if (el === face) {
      const p = el.props.find((x) => x.list);
      if (!p || el.props.length !== 1) throw new Error('faces must be one list property');
      const readCount = reader(view, p.countType);
      const readIndex = reader(view, p.type);
      const cb = TYPE_BYTES[p.countType];
      const ib = TYPE_BYTES[p.type];
      if (!readCount || !readIndex) throw new Error(`face list ${p.countType} ${p.type} is not supported`);
      const tris = [];
      for (let i = 0; i < el.count; i += 1) {
        if (offset + cb > buffer.byteLength) throw new Error('the PLY is truncated (faces)');
        const n = readCount(offset);
        offset += cb;
        if (offset + n * ib > buffer.byteLength) throw new Error('the PLY is truncated (faces)');
        const first = readIndex(offset);
        // A polygon as a fan of triangles.
        for (let k = 1; k + 1 < n; k += 1) tris.push(first, readIndex(offset + k * ib), readIndex(offset + (k + 1) * ib));
        offset += n * ib;
      }
      out.indices = Uint32Array.from(tris);
      for (const v of out.indices) if (v >= vertex.count) throw new Error(`a face names vertex ${v} of ${vertex.count}`);
    } else {
      throw new Error(`element ${el.name} is not understood`);
    }
  }
  return out;
}

const VERTEX_SHADER = `
attribute vec3 position; attribute vec3 normal; attribute vec3 color;
uniform mat4 modelView; uniform mat4 projection;
varying vec3 vNormal; varying vec3 vColor;
void main() {
  vNormal = mat3(modelView) * normal;
  vColor = color;
  gl_Position = projection * modelView * vec4(position, 1.0);
}`;
const FRAGMENT_SHADER = `
precision mediump float;
varying vec3 vNormal; varying vec3 vColor;
void main() {
  float lambert = abs(normalize(vNormal).z);
  gl_FragColor = vec4(vColor * (0.25 + 0.75 * lambert), 1.0);
}`;

function multiply(a, b) {
  const o = new Float32Array(16);
  for (let c = 0; c < 4; c += 1) for (let r = 0; r < 4; r += 1) {
    let s = 0;
    for (let k = 0; k < 4; k += 1) s += a[k * 4 + r] * b[c * 4 + k];
    o[c * 4 + r] = s;
  }
  return o;
}
const rotX = (t) => new Float32Array([1, 0, 0, 0, 0, Math.cos(t), Math.sin(t), 0, 0, -Math.sin(t), Math.cos(t), 0, 0, 0, 0, 1]);
const rotY = (t) => new Float32Array([Math.cos(t), 0, -Math.sin(t), 0, 0, 1, 0, 0, Math.sin(t), 0, Math.cos(t), 0, 0, 0, 0, 1]);
const translate = (x, y, z) => new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, x, y, z, 1]);
function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2);
  return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, (2 * far * near) / (near - far), 0]);
}

// Draws `mesh` (parsePly's) into `canvas`; returns {draw, litFraction}, or
// throws when the browser has no WebGL (or no 32-bit indices).
export function showMesh(canvas, mesh) {
  const gl = canvas.getContext('webgl', { preserveDrawingBuffer: true, antialias: true });
  if (!gl) throw new Error('this browser has no WebGL');
  if (!gl.getExtension('OES_element_index_uint')) throw new Error('this browser\'s WebGL lacks 32-bit indices');
  const compile = (type, src) => {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(sh));
    return sh;
  };
  const prog = gl.createProgram();
  gl.attachShader(prog, compile(gl.VERTEX_SHADER, VERTEX_SHADER));
  gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FRAGMENT_SHADER));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
  gl.useProgram(prog);

  // Centre the mesh; the PLY is in the rig frame (metres).
  const min = [Infinity, Infinity, Infinity];
  const max = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < mesh.positions.length; i += 1) {
    const v = mesh.positions[i];
    if (v < min[i % 3]) min[i % 3] = v;
    if (v > max[i % 3]) max[i % 3] = v;
  }
  const centre = min.map((m, i) => (m + max[i]) / 2);
  const radius = Math.max(1e-6, Math.hypot(max[0] - min[0], max[1] - min[1], max[2] - min[2]) / 2);

  const attribute = (name, data, size, type, normalized) => {
    const buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
    const loc = gl.getAttribLocation(prog, name);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, type, normalized, 0, 0);
  };
  attribute('position', mesh.positions, 3, gl.FLOAT, false);
  attribute('normal', mesh.normals, 3, gl.FLOAT, false);
  attribute('color', mesh.colors, 3, gl.UNSIGNED_BYTE, true);
  const ibuf = gl.createBuffer();
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ibuf);
  gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, mesh.indices, gl.STATIC_DRAW);
  const uModelView = gl.getUniformLocation(prog, 'modelView');
  const uProjection = gl.getUniformLocation(prog, 'projection');
  gl.enable(gl.DEPTH_TEST);

  // The rig frame has y up and the cameras on +z looking at -z (config/rig.sim.json):
  // start looking from +z.
  let yaw = 0;
  let pitch = 0;
  let distance = radius * 3;
  function draw() {
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.07, 0.07, 0.07, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const model = multiply(rotX(pitch), multiply(rotY(yaw), translate(-centre[0], -centre[1], -centre[2])));
    gl.uniformMatrix4fv(uModelView, false, multiply(translate(0, 0, -distance), model));
    gl.uniformMatrix4fv(uProjection, false, perspective(Math.PI / 6, canvas.width / canvas.height, distance / 100, distance * 10));
    gl.drawElements(gl.TRIANGLES, mesh.indices.length, gl.UNSIGNED_INT, 0);
  }

  let drag = null;
  canvas.addEventListener('pointerdown', (e) => { drag = { x: e.clientX, y: e.clientY }; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener('pointerup', () => { drag = null; });
  canvas.addEventListener('pointermove', (e) => {
    if (!drag) return;
    yaw += (e.clientX - drag.x) * 0.01;
    pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - drag.y) * 0.01));
    drag = { x: e.clientX, y: e.clientY };
    requestAnimationFrame(draw);
  });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    distance = Math.max(radius * 1.2, Math.min(radius * 20, distance * Math.exp(e.deltaY * 0.001)));
    requestAnimationFrame(draw);
  }, { passive: false });

  // The share of the canvas the mesh covers (not the clear colour), so a
  // test can tell a drawn mesh from an empty view.
  function litFraction() {
    const px = new Uint8Array(canvas.width * canvas.height * 4);
    gl.readPixels(0, 0, canvas.width, canvas.height, gl.RGBA, gl.UNSIGNED_BYTE, px);
    let lit = 0;
    for (let i = 0; i < px.length; i += 4) if (Math.abs(px[i] - 18) > 4 || Math.abs(px[i + 1] - 18) > 4) lit += 1;
    return lit / (canvas.width * canvas.height);
  }
  draw();
  return { draw, litFraction };
}
