// Thumbnails and histograms of frame previews. The daemon serves a frame as
// an 8-bit preview (`?preview=png&size=N`) scaled linearly from the sensor's
// full range, so a preview value of 255 is a saturated (or nearly saturated)
// sensor value: the saturated fraction marked on each histogram.

export const HISTOGRAM_BINS = 64;

// Loads `url` as an <img>, decoded and ready to be placed on screen.
export function loadImage(url, timeoutMs = 15000) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.decoding = 'async';
    const timer = setTimeout(() => {
      img.src = '';
      reject(new Error(`image ${url} did not load within ${timeoutMs / 1000} s`));
    }, timeoutMs);
    img.onload = () => {
      clearTimeout(timer);
      img.decode().then(() => resolve(img), () => resolve(img));
    };
    img.onerror = () => {
      clearTimeout(timer);
      reject(new Error(`image ${url} could not be loaded`));
    };
    img.src = url;
  });
}

// {bins, saturatedFraction, maxValue} of the image's luminance (grey frames:
// R = G = B, so the red channel is the value).
export function analyse(img) {
  const w = img.naturalWidth;
  const h = img.naturalHeight;
  const canvas = document.createElement('canvas');
  canvas.width = w;
  canvas.height = h;
  const ctx = canvas.getContext('2d', { willReadFrequently: true });
  ctx.drawImage(img, 0, 0);
  const data = ctx.getImageData(0, 0, w, h).data;
  const bins = new Array(HISTOGRAM_BINS).fill(0);
  let saturated = 0;
  let maxValue = 0;
  for (let i = 0; i < data.length; i += 4) {
    const v = data[i];
    bins[(v * HISTOGRAM_BINS) >> 8] += 1;
    if (v >= 255) saturated += 1;
    if (v > maxValue) maxValue = v;
  }
  const n = Math.max(1, w * h);
  return { bins, saturatedFraction: saturated / n, maxValue };
}

// Draws the histogram (log counts) into `canvas`, the saturated bin in red
// with the fraction written beside it.
export function drawHistogram(canvas, stats) {
  const ctx = canvas.getContext('2d');
  const { width: w, height: h } = canvas;
  ctx.fillStyle = '#000';
  ctx.fillRect(0, 0, w, h);
  const logs = stats.bins.map((c) => Math.log1p(c));
  const top = Math.max(...logs, 1);
  const bw = w / stats.bins.length;
  stats.bins.forEach((c, i) => {
    const bh = (logs[i] / top) * (h - 2);
    const last = i === stats.bins.length - 1;
    ctx.fillStyle = last && stats.saturatedFraction > 0 ? '#ff3b30' : '#d0d0d0';
    ctx.fillRect(i * bw, h - bh, Math.max(1, bw - 0.5), bh);
  });
  if (stats.saturatedFraction > 0) {
    ctx.fillStyle = '#ff3b30';
    ctx.fillRect(w - 3, 0, 3, h);
  }
}

export function percent(fraction) {
  if (fraction === undefined || fraction === null || Number.isNaN(fraction)) return '–';
  if (fraction > 0 && fraction < 0.001) return '<0.1 %';
  return fraction === 0 ? "0 %" : `${(fraction * 100).toFixed(1)} %`;
}
