// The report's trajectory player (neuroflock.workflows.player): decodes the runs of the
// player-data element and draws them; no network, no library.
(() => {
const root = document.getElementById('trajectory-player');
const DATA = JSON.parse(document.getElementById('player-data').textContent);
const $ = id => document.getElementById(id);
const scene = $('pl-scene'), curves = $('pl-curves');
const sel = {ev: $('pl-eval'), ctrl: $('pl-ctrl'), run: $('pl-run'), speed: $('pl-speed')};
const cache = new Map();
let cur = null, frame = 0, playing = false, last = 0;

// Inflate (RFC 1950/1951) of a zlib stream into a buffer of the known size `size`:
// synchronous and self-contained, after Mark Adler's puff.c.
const LBASE = [3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83,
  99, 115, 131, 163, 195, 227, 258];
const LEXT = [0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0];
const DBASE = [1, 2, 3, 4, 5, 7, 9, 13, 17, 25, 33, 49, 65, 97, 129, 193, 257, 385, 513, 769,
  1025, 1537, 2049, 3073, 4097, 6145, 8193, 12289, 16385, 24577];
const DEXT = [0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12,
  12, 13, 13];
const ORDER = [16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15];

function huffman(lengths) {
  const count = new Array(16).fill(0), offs = new Array(16).fill(0);
  const symbol = new Array(lengths.length);
  for (const l of lengths) count[l]++;
  for (let l = 1; l < 15; l++) offs[l + 1] = offs[l] + count[l];
  lengths.forEach((l, s) => { if (l) symbol[offs[l]++] = s; });
  return {count, symbol};
}

function inflate(src, size) {
  const out = new Uint8Array(size);
  let pos = 2, buf = 0, have = 0, op = 0;
  const bits = n => {
    while (have < n) {
      if (pos >= src.length) throw new Error('player: coded data end early');
      buf |= src[pos++] << have; have += 8;
    }
    const v = buf & ((1 << n) - 1); buf >>>= n; have -= n; return v;
  };
  const decode = h => {
    let code = 0, first = 0, index = 0;
    for (let len = 1; len < 16; len++) {
      code |= bits(1);
      const c = h.count[len];
      if (code - c < first) return h.symbol[index + code - first];
      index += c; first = (first + c) << 1; code <<= 1;
    }
    throw new Error('player: bad Huffman code');
  };
  const put = b => { if (op >= size) throw new Error('player: coded data too long'); out[op++] = b; };
  let last = 0;
  while (!last) {
    last = bits(1);
    const type = bits(2);
    if (type === 0) {
      buf = 0; have = 0;
      const len = src[pos] | (src[pos + 1] << 8);
      pos += 4;
      for (let i = 0; i < len; i++) put(src[pos++]);
      continue;
    }
    let lit, dist;
    if (type === 1) {
      const l = [];
      for (let s = 0; s < 288; s++) l.push(s < 144 ? 8 : s < 256 ? 9 : s < 280 ? 7 : 8);
      lit = huffman(l); dist = huffman(new Array(30).fill(5));
    } else if (type === 2) {
      const nlen = bits(5) + 257, ndist = bits(5) + 1, ncode = bits(4) + 4;
      const cl = new Array(19).fill(0);
      for (let i = 0; i < ncode; i++) cl[ORDER[i]] = bits(3);
      const ch = huffman(cl), l = [];
      while (l.length < nlen + ndist) {
        const s = decode(ch);
        if (s < 16) l.push(s);
        else {
          const [v, k] = s === 16 ? [l[l.length - 1], 3 + bits(2)] : s === 17 ? [0, 3 + bits(3)] : [0, 11 + bits(7)];
          for (let i = 0; i < k; i++) l.push(v);
        }
      }
      lit = huffman(l.slice(0, nlen)); dist = huffman(l.slice(nlen));
    } else throw new Error('player: bad block type');
    for (;;) {
      let s = decode(lit);
      if (s < 256) { put(s); continue; }
      if (s === 256) break;
      s -= 257;
      const len = LBASE[s] + bits(LEXT[s]), d = decode(dist), back = DBASE[d] + bits(DEXT[d]);
      if (back > op) throw new Error('player: bad distance');
      for (let i = 0; i < len; i++) put(out[op - back]);
    }
  }
  if (op !== size) throw new Error('player: coded data of the wrong size');
  return out;
}

function series(enc, frames, width) {
  const d = enc.lo.length, count = frames * width * d, out = new Float64Array(count);
  const b = inflate(Uint8Array.from(atob(enc.data), c => c.charCodeAt(0)), 2 * count);
  for (let s = 0; s < width * d; s++) {
    const a = Math.floor(s / d), k = s % d;
    let e = 0, q = 0;
    for (let t = 0; t < frames; t++) {
      const i = s * frames + t, z = b[i] | (b[count + i] << 8);
      e = (e + ((z >>> 1) ^ -(z & 1))) & 0xffff;
      q = (q + e) & 0xffff;
      out[(t * width + a) * d + k] = enc.lo[k] + enc.step * q;
    }
  }
  return out;
}

function stepsOf(r) {
  if (r.steps.list) return r.steps.list;
  const s = [];
  for (let t = 0; t < r.frames - 1; t++) s.push(t * r.steps.stride);
  s.push(r.steps.last);
  return s;
}

function load(ei, ci, ri) {
  const id = ei + '/' + ci + '/' + ri;
  if (!cache.has(id)) {
    const r = DATA.evaluations[ei].controllers[ci].runs[ri];
    const m = r.n + r.P;
    const pos = series(r.pos, r.frames, m), D = series(r.D, r.frames, 1), VC = series(r.VC, r.frames, 1);
    const t = stepsOf(r).map(s => s * r.dt);
    cache.set(id, Object.assign({}, r, {id, pos, D, VC, t, view: view(r, pos)}));
  }
  return cache.get(id);
}

function centroid(r, pos, t) {
  let x = 0, y = 0;
  for (let a = 0; a < r.n; a++) { const i = (t * (r.n + r.P) + a) * r.d; x += pos[i]; y += pos[i + 1]; }
  return [x / r.n, y / r.n];
}

function view(r, pos) {
  // One scale for the whole run: the flock's largest reach from its centroid, plus room.
  let half = 5;
  for (let t = 0; t < r.frames; t++) {
    const [cx, cy] = centroid(r, pos, t);
    for (let a = 0; a < r.n; a++) {
      const i = (t * (r.n + r.P) + a) * r.d;
      half = Math.max(half, Math.abs(pos[i] - cx), Math.abs(pos[i + 1] - cy));
    }
  }
  return half * 1.25 + r.dmin;
}

function closePairs(r, t) {
  const out = [], m = r.n + r.P, p = cur.pos;
  for (let a = 0; a < r.n; a++) for (let b = a + 1; b < r.n; b++) {
    let s = 0;
    for (let k = 0; k < r.d; k++) { const u = p[(t * m + a) * r.d + k] - p[(t * m + b) * r.d + k]; s += u * u; }
    if (s < r.dmin * r.dmin) out.push([a, b]);
  }
  return out;
}

function hash(canvas) {
  const px = new Uint32Array(canvas.getContext('2d').getImageData(0, 0, canvas.width, canvas.height).data.buffer);
  let h = 2166136261;
  for (let i = 0; i < px.length; i++) h = Math.imul(h ^ px[i], 16777619);
  return (h >>> 0).toString(16);
}

function drawScene(pairs) {
  const r = cur, g = scene.getContext('2d'), W = scene.width, m = r.n + r.P;
  const [cx, cy] = centroid(r, r.pos, frame), sc = W / (2 * r.view);
  const X = x => W / 2 + (x - cx) * sc, Y = y => W / 2 - (y - cy) * sc;
  const P = (t, a) => { const i = (t * m + a) * r.d; return [r.pos[i], r.pos[i + 1]]; };
  g.clearRect(0, 0, W, W); g.fillStyle = '#fff'; g.fillRect(0, 0, W, W);
  g.fillStyle = '#999'; g.strokeStyle = '#666';
  for (const [kind, ox, oy, p1, p2, th] of r.obstacles) {
    g.beginPath();
    if (kind === 0) g.arc(X(ox), Y(oy), p1 * sc, 0, 2 * Math.PI);
    else { const c = Math.cos(th), s = Math.sin(th);
      [[1, 1], [-1, 1], [-1, -1], [1, -1]].forEach(([u, v], j) => {
        const x = ox + u * p1 * c - v * p2 * s, y = oy + u * p1 * s + v * p2 * c;
        j ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y)); }); g.closePath(); }
    g.fill(); g.stroke();
  }
  if (r.target) {
    const [tx, ty] = [X(r.target[0]), Y(r.target[1])];
    g.strokeStyle = '#080'; g.setLineDash([4, 4]); g.beginPath();
    g.arc(tx, ty, r.target_radius * sc, 0, 2 * Math.PI); g.stroke(); g.setLineDash([]);
    g.beginPath(); g.moveTo(tx - 6, ty); g.lineTo(tx + 6, ty); g.moveTo(tx, ty - 6); g.lineTo(tx, ty + 6); g.stroke();
  }
  g.strokeStyle = 'rgba(31,119,180,.35)'; g.lineWidth = 1;
  for (let a = 0; a < m; a++) {
    g.beginPath();
    for (let t = Math.max(0, frame - 10); t <= frame; t++) { const [x, y] = P(t, a);
      t === Math.max(0, frame - 10) ? g.moveTo(X(x), Y(y)) : g.lineTo(X(x), Y(y)); }
    g.stroke();
  }
  const close = new Set(pairs.flat());
  for (let a = 0; a < r.n; a++) {
    const [x, y] = P(frame, a);
    g.beginPath(); g.arc(X(x), Y(y), Math.max(1.5, r.dmin / 2 * sc), 0, 2 * Math.PI);
    g.fillStyle = close.has(a) ? 'rgba(214,39,40,.55)' : 'rgba(31,119,180,.55)'; g.fill();
  }
  g.strokeStyle = '#d62728'; g.lineWidth = 2;
  for (const [a, b] of pairs) { const [x1, y1] = P(frame, a), [x2, y2] = P(frame, b);
    g.beginPath(); g.moveTo(X(x1), Y(y1)); g.lineTo(X(x2), Y(y2)); g.stroke(); }
  g.lineWidth = 1;
  for (let a = r.n; a < m; a++) {
    const [x, y] = P(frame, a);
    g.fillStyle = '#d00'; g.beginPath(); g.arc(X(x), Y(y), Math.max(3, 0.5 * sc), 0, 2 * Math.PI); g.fill();
    g.strokeStyle = '#d00'; g.setLineDash([3, 3]); g.beginPath();
    g.arc(X(x), Y(y), r.dpred_min * sc, 0, 2 * Math.PI); g.stroke(); g.setLineDash([]);
  }
  // Scale bar: 10 length units (or 1 or 100 to suit the view).
  const bar = Math.pow(10, Math.round(Math.log10(r.view / 2)));
  g.strokeStyle = '#000'; g.fillStyle = '#000'; g.lineWidth = 3; g.beginPath();
  g.moveTo(10, W - 12); g.lineTo(10 + bar * sc, W - 12); g.stroke(); g.lineWidth = 1;
  g.font = '12px sans-serif'; g.fillText(bar + ' length units', 10, W - 18);
  if (r.d === 3) g.fillText('x-y projection of a 3D run', 10, 16);
  return sc;
}

function panel(g, x0, y0, w, h, t, v, log, name) {
  const f = log ? (u => Math.log10(Math.max(u, 1e-12))) : (u => u);
  let lo = Infinity, hi = -Infinity;
  for (const u of v) { lo = Math.min(lo, f(u)); hi = Math.max(hi, f(u)); }
  if (hi - lo < 1e-9) { lo -= 1; hi += 1; }
  const T = t[t.length - 1] || 1;
  const X = s => x0 + (s / T) * w, Y = u => y0 + h - ((f(u) - lo) / (hi - lo)) * h;
  g.strokeStyle = '#bbb'; g.strokeRect(x0, y0, w, h);
  g.strokeStyle = '#1f77b4'; g.lineWidth = 1.5; g.beginPath();
  v.forEach((u, i) => i ? g.lineTo(X(t[i]), Y(u)) : g.moveTo(X(t[i]), Y(u))); g.stroke();
  g.lineWidth = 1; g.fillStyle = '#000'; g.font = '12px sans-serif';
  const fmt = u => (log ? Math.pow(10, u) : u).toPrecision(3);
  g.fillText(name + (log ? ' (log scale)' : ''), x0 + 4, y0 + 14);
  g.fillText(fmt(hi), x0 - 44, y0 + 10); g.fillText(fmt(lo), x0 - 44, y0 + h);
  g.fillText('0', x0, y0 + h + 14); g.fillText(T.toFixed(1), x0 + w - 28, y0 + h + 14);
  g.strokeStyle = '#d62728'; g.beginPath(); g.moveTo(X(t[frame]), y0); g.lineTo(X(t[frame]), y0 + h); g.stroke();
  g.fillStyle = '#d62728'; g.beginPath(); g.arc(X(t[frame]), Y(v[frame]), 3, 0, 2 * Math.PI); g.fill();
}

function drawCurves() {
  const g = curves.getContext('2d'), W = curves.width, H = curves.height, r = cur;
  g.fillStyle = '#fff'; g.fillRect(0, 0, W, H);
  const h = (H - 70) / 2;
  panel(g, 50, 10, W - 60, h, r.t, r.D, false, 'diameter D');
  panel(g, 50, 40 + h, W - 60, h, r.t, r.VC, [...r.VC].every(u => u > 0), 'velocity convergence VC');
  g.fillStyle = '#000'; g.fillText('time', W / 2, H - 4);
}

function draw() {
  if (!cur) return;
  const pairs = closePairs(cur, frame);
  const scale = drawScene(pairs); drawCurves();
  $('pl-scrub').value = frame;
  $('pl-readout').textContent = 't = ' + cur.t[frame].toFixed(2) + ' of ' + cur.t[cur.frames - 1].toFixed(2) +
    ', frame ' + (frame + 1) + '/' + cur.frames + ', D = ' + cur.D[frame].toFixed(3) +
    ', VC = ' + cur.VC[frame].toPrecision(3) + ', pairs closer than dmin = ' + cur.dmin + ': ' + pairs.length;
  const ds = root.dataset, [ei, ci] = cur.id.split('/').map(Number);
  Object.assign(ds, {eval: DATA.evaluations[ei].key, controller: DATA.evaluations[ei].controllers[ci].label,
    run: cur.run, frame, frames: cur.frames, closePairs: pairs.length, time: cur.t[frame],
    scale, sceneHash: hash(scene), curvesHash: hash(curves), ready: '1'});
}

function fill(select, items) {
  select.innerHTML = '';
  items.forEach((text, i) => { const o = document.createElement('option'); o.value = i; o.textContent = text; select.appendChild(o); });
}

function controllers() { return DATA.evaluations[+sel.ev.value].controllers; }

function show(keepFrame) {
  const want = keepFrame ? frame : 0;
  root.dataset.ready = '0';
  let r;
  try { r = load(+sel.ev.value, +sel.ctrl.value, +sel.run.value); } catch (e) {
    $('pl-readout').textContent = 'this run could not be decoded: ' + e.message;
    throw e;
  }
  cur = r; frame = Math.min(want, r.frames - 1);
  $('pl-scrub').max = r.frames - 1;
  draw();
}

function onEval() {
  fill(sel.ctrl, controllers().map(c => c.label)); onCtrl();
}
function onCtrl() {
  const keep = sel.run.value;
  fill(sel.run, controllers()[+sel.ctrl.value].runs.map(r => 'run ' + r.run));
  if (keep && +keep < sel.run.options.length) sel.run.value = keep;
  show(false);
}

function tick(now) {
  if (!playing || !cur) return;
  const fps = (1 / Math.max((cur.t[1] - cur.t[0]) || 1, 1e-9)) * +sel.speed.value;
  const adv = Math.floor((now - last) / 1000 * fps);
  if (adv > 0) { last = now; frame = Math.min(frame + adv, cur.frames - 1); draw(); }
  if (frame >= cur.frames - 1) setPlaying(false);
  else setTimeout(() => tick(performance.now()), 15);
}
function setPlaying(on) {
  playing = on; $('pl-play').textContent = on ? 'pause' : 'play';
  if (on) { if (cur && frame >= cur.frames - 1) frame = 0; last = performance.now(); tick(last); }
}
function stepBy(k) { if (!cur) return; setPlaying(false); frame = Math.max(0, Math.min(cur.frames - 1, frame + k)); draw(); }

fill(sel.ev, DATA.evaluations.map(e => e.key));
sel.ev.onchange = onEval; sel.ctrl.onchange = onCtrl; sel.run.onchange = () => show(true);
$('pl-play').onclick = () => setPlaying(!playing);
$('pl-back').onclick = () => stepBy(-1); $('pl-step').onclick = () => stepBy(1);
$('pl-scrub').oninput = e => { setPlaying(false); frame = +e.target.value; draw(); };
root.addEventListener('keydown', e => {
  if (e.key === ' ') { setPlaying(!playing); e.preventDefault(); }
  if (e.key === 'ArrowRight') stepBy(1); if (e.key === 'ArrowLeft') stepBy(-1);
});
root.player = {show, stepBy, setPlaying, inflate};

// #player=EVAL/CONTROLLER/RUN/FRAME opens that run at that frame.
const m = /player=([^/]+)\/([^/]+)\/(\d+)(?:\/(\d+))?/.exec(decodeURIComponent(location.hash));
if (m) {
  const ei = DATA.evaluations.findIndex(e => e.key === m[1]);
  if (ei >= 0) {
    sel.ev.value = ei; fill(sel.ctrl, controllers().map(c => c.label));
    const ci = controllers().findIndex(c => c.label === m[2]);
    if (ci >= 0) sel.ctrl.value = ci;
    fill(sel.run, controllers()[+sel.ctrl.value].runs.map(r => 'run ' + r.run));
    const ri = controllers()[+sel.ctrl.value].runs.findIndex(r => r.run === +m[3]);
    if (ri >= 0) sel.run.value = ri;
    frame = +(m[4] || 0);
    show(true); root.scrollIntoView();
  } else onEval();
} else onEval();
})();
