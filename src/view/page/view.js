// kinectd's live view: the events of /events (Server-Sent Events, listed in
// ARCHITECTURE.md) drawn with plain WebGL. Points are kept per keyframe in
// the keyframe's camera frame and placed by its pose, so that the
// adjustment after the session re-places them by changing only the pose.
'use strict';
(function () {
  const PAGE_POINTS = Number('__PAGE_POINTS__');
  const SPARK_SECONDS = 10;
  const COLOURS = { tracking: [0.25, 0.75, 0.37], weak: [0.94, 0.71, 0.16], lost: [0.9, 0.28, 0.3], relocalised: [0.64, 0.43, 0.91] };
  const token = new URLSearchParams(location.search).get('token');
  const $ = (id) => document.getElementById(id);

  // ---- small matrix helpers (column-major 4x4, as WebGL wants) ----
  const M = {
    identity() { return [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]; },
    mul(a, b) {
      const o = new Array(16);
      for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
        o[c * 4 + r] = s;
      }
      return o;
    },
    // world_from_camera from t (x y z) and q (x y z w)
    pose(t, q) {
      const [x, y, z, w] = q;
      return [
        1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w), 0,
        2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w), 0,
        2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y), 0,
        t[0], t[1], t[2], 1,
      ];
    },
    apply(m, p) {
      return [
        m[0] * p[0] + m[4] * p[1] + m[8] * p[2] + m[12],
        m[1] * p[0] + m[5] * p[1] + m[9] * p[2] + m[13],
        m[2] * p[0] + m[6] * p[1] + m[10] * p[2] + m[14],
      ];
    },
    perspective(fovy, aspect, near, far) {
      const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
      return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
    },
    lookAt(eye, target, up) {
      const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
      const norm = (v) => { const l = Math.hypot(v[0], v[1], v[2]) || 1; return [v[0] / l, v[1] / l, v[2] / l]; };
      const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
      const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
      const f = norm(sub(target, eye)), s = norm(cross(f, up)), u = cross(s, f);
      return [s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0, -dot(s, eye), -dot(u, eye), dot(f, eye), 1];
    },
  };

  // ---- WebGL ----
  const canvas = $('map');
  // No multisampling: with software GL it costs more than the rest of the page.
  const gl = canvas.getContext('webgl', { antialias: false });
  const view = {
    frames: 0, keyframes: 0, points: 0, draws: 0, state: 'waiting', adjusted: false, ended: false,
    webgl: !!gl, session: null, events: 0,
  };
  window.kinectdView = view;
  if (!gl) {
    $('error').textContent = 'This browser has no WebGL: the map cannot be drawn (the numbers still update).';
  }
  function program(vs, fs) {
    const p = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      gl.attachShader(p, s);
    }
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }
  let prog = null;
  if (gl) {
    prog = program(
      'attribute vec3 position; attribute vec3 colour; uniform mat4 mvp; uniform float size; varying vec3 c;' +
      'void main() { gl_Position = mvp * vec4(position, 1.0); gl_PointSize = size; c = colour; }',
      'precision mediump float; varying vec3 c; void main() { gl_FragColor = vec4(c, 1.0); }');
    prog.position = gl.getAttribLocation(prog, 'position');
    prog.colour = gl.getAttribLocation(prog, 'colour');
    prog.mvp = gl.getUniformLocation(prog, 'mvp');
    prog.size = gl.getUniformLocation(prog, 'size');
    gl.enable(gl.DEPTH_TEST);
    gl.clearColor(0.08, 0.09, 0.11, 1);
  }
  // A vertex buffer of interleaved x y z r g b floats.
  function buffer(data) {
    if (!gl) return null;
    const b = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, b);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(data), gl.STATIC_DRAW);
    return { b, n: data.length / 6 };
  }
  function drawBuffer(buf, mode, mvp, size) {
    if (!buf || buf.n === 0) return;
    gl.uniformMatrix4fv(prog.mvp, false, new Float32Array(mvp));
    gl.uniform1f(prog.size, size || 1);
    gl.bindBuffer(gl.ARRAY_BUFFER, buf.b);
    gl.enableVertexAttribArray(prog.position);
    gl.enableVertexAttribArray(prog.colour);
    gl.vertexAttribPointer(prog.position, 3, gl.FLOAT, false, 24, 0);
    gl.vertexAttribPointer(prog.colour, 3, gl.FLOAT, false, 24, 12);
    gl.drawArrays(mode, 0, buf.n);
  }

  // ---- what is drawn ----
  let keyframes = new Map(); // index -> {xyz (Int32 mm), rgb, pose, buf}
  let path = [];             // {index, time, state, t, q}
  let adjusted = null;       // {poses: Map(index -> matrix), path: [...], loops: [[a, b]]}
  let pathBuf = null, loopBuf = null, frustumBuf = null;
  let latest = null;         // the last frame event
  let dirty = true;

  function reset() {
    if (gl) for (const k of keyframes.values()) if (k.buf) gl.deleteBuffer(k.buf.b);
    keyframes = new Map(); path = []; adjusted = null; latest = null;
    spark.inliers = []; spark.rmse = [];
    view.frames = 0; view.keyframes = 0; view.points = 0; view.adjusted = false; view.ended = false;
    follow = true; dirty = true;
  }
  function keyframeBuffer(k) {
    const d = [];
    for (let i = 0; i < k.xyz.length; i += 3) {
      d.push(k.xyz[i] / 1000, k.xyz[i + 1] / 1000, k.xyz[i + 2] / 1000,
        k.rgb[i] / 255, k.rgb[i + 1] / 255, k.rgb[i + 2] / 255);
    }
    if (k.buf && gl) gl.deleteBuffer(k.buf.b);
    k.buf = buffer(d);
  }
  // Past the page's budget, the oldest keyframes keep every other point.
  function thinToBudget() {
    let total = 0;
    for (const k of keyframes.values()) total += k.xyz.length / 3;
    for (const k of keyframes.values()) {
      if (total <= PAGE_POINTS) break;
      const n = k.xyz.length / 3;
      if (n < 64) continue;
      const xyz = [], rgb = [];
      for (let i = 0; i < n; i += 2) {
        xyz.push(k.xyz[3 * i], k.xyz[3 * i + 1], k.xyz[3 * i + 2]);
        rgb.push(k.rgb[3 * i], k.rgb[3 * i + 1], k.rgb[3 * i + 2]);
      }
      k.xyz = xyz; k.rgb = rgb;
      total -= n - xyz.length / 3;
      keyframeBuffer(k);
    }
    view.points = total;
  }
  function rebuildPath() {
    const d = [];
    if (adjusted) {
      for (const p of adjusted.path) d.push(p.t[0], p.t[1], p.t[2], 0.3, 0.56, 0.91);
    } else {
      for (const p of path) { const c = COLOURS[p.state] || COLOURS.tracking; d.push(p.t[0], p.t[1], p.t[2], c[0], c[1], c[2]); }
    }
    pathBuf = buffer(d);
    if (adjusted) {
      const l = [];
      for (const [a, b] of adjusted.loops) {
        const pa = adjusted.poses.get(a), pb = adjusted.poses.get(b);
        if (!pa || !pb) continue;
        l.push(pa[12], pa[13], pa[14], 1, 0.55, 0.1, pb[12], pb[13], pb[14], 1, 0.55, 0.1);
      }
      loopBuf = buffer(l);
    } else {
      loopBuf = null;
    }
    dirty = true;
  }
  // The camera as a frustum in its own frame (x right, y down, z ahead).
  function frustum() {
    const s = 0.12, w = 0.08, h = 0.06;
    const c = latest ? (COLOURS[latest.state] || COLOURS.tracking) : [1, 1, 1];
    const corners = [[-w, -h, s], [w, -h, s], [w, h, s], [-w, h, s]];
    const d = [];
    const seg = (a, b) => d.push(a[0], a[1], a[2], c[0], c[1], c[2], b[0], b[1], b[2], c[0], c[1], c[2]);
    for (let i = 0; i < 4; i++) { seg([0, 0, 0], corners[i]); seg(corners[i], corners[(i + 1) % 4]); }
    seg([-w / 3, -h, s], [0, -h * 1.6, s]); seg([0, -h * 1.6, s], [w / 3, -h, s]); // "up" tick
    return buffer(d);
  }

  // ---- the orbit camera: world y points down (the first camera's), so up is -y ----
  const orbit = { target: [0, 0, 1], distance: 3, yaw: Math.PI, pitch: 0.5 };
  let follow = true;
  function viewMatrix() {
    const cp = Math.cos(orbit.pitch), sp = Math.sin(orbit.pitch);
    const eye = [
      orbit.target[0] + orbit.distance * cp * Math.sin(orbit.yaw),
      orbit.target[1] - orbit.distance * sp,
      orbit.target[2] + orbit.distance * cp * Math.cos(orbit.yaw),
    ];
    return M.lookAt(eye, orbit.target, [0, -1, 0]);
  }
  let drag = null;
  canvas.addEventListener('contextmenu', (e) => e.preventDefault());
  canvas.addEventListener('mousedown', (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; follow = false; });
  window.addEventListener('mouseup', () => { drag = null; });
  window.addEventListener('mousemove', (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const k = orbit.distance * 0.0015, c = Math.cos(orbit.yaw), s = Math.sin(orbit.yaw);
      orbit.target[0] -= (c * dx) * k;
      orbit.target[2] -= (-s * dx) * k;
      orbit.target[1] -= dy * k;
    } else {
      orbit.yaw -= dx * 0.005;
      orbit.pitch = Math.max(-1.5, Math.min(1.5, orbit.pitch + dy * 0.005));
    }
    invalidate(true);
  });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    orbit.distance = Math.max(0.2, Math.min(200, orbit.distance * Math.exp(e.deltaY * 0.001)));
    follow = false; invalidate(true);
  }, { passive: false });
  canvas.addEventListener('dblclick', () => { follow = true; invalidate(true); });

  // Drawing on demand: at most every REDRAW_MS for what the events change
  // (a session's frames come 30 times a second; the eye needs far fewer,
  // and a browser on the capture laptop shares its cores with
  // registration), at once while the view is dragged.
  const REDRAW_MS = 200;
  let lastDraw = 0, pending = null;
  function invalidate(now) {
    dirty = true;
    if (pending) return;
    const wait = now ? 0 : Math.max(0, REDRAW_MS - (performance.now() - lastDraw));
    pending = setTimeout(() => requestAnimationFrame(() => { pending = null; render(); }), wait);
  }
  function render() {
    lastDraw = performance.now();
    if (numbersDirty) showNumbers();
    if (pathDirty) { pathDirty = false; rebuildPath(); }
    if (!gl || !dirty) return;
    dirty = false;
    draw();
  }
  function draw() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.floor(canvas.clientWidth * dpr)), h = Math.max(1, Math.floor(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (follow && latest) {
      const m = poseOf(latest.index, latest);
      orbit.target = M.apply(m, [0, 0, 1]);
    }
    const vp = M.mul(M.perspective(0.9, w / h, 0.05, 500), viewMatrix());
    gl.useProgram(prog);
    for (const [index, k] of keyframes) {
      drawBuffer(k.buf, gl.POINTS, M.mul(vp, poseOf(index, k)), 2 * dpr);
    }
    drawBuffer(pathBuf, gl.LINE_STRIP, vp);
    drawBuffer(loopBuf, gl.LINES, vp);
    if (latest) {
      frustumBuf = frustumBuf || frustum();
      drawBuffer(frustumBuf, gl.LINES, M.mul(vp, poseOf(latest.index, latest)));
    }
    view.draws++;
  }
  // A keyframe's or frame's pose: the adjusted one once there is one.
  function poseOf(index, live) {
    if (adjusted && adjusted.poses.has(index)) return adjusted.poses.get(index);
    return live.matrix || (live.matrix = M.pose(live.t, live.q));
  }
  window.addEventListener('resize', () => invalidate(true));

  // ---- sparklines and numbers ----
  const spark = { inliers: [], rmse: [] };
  function sparkline(id, series, colour) {
    const c = $(id), g = c.getContext('2d');
    g.clearRect(0, 0, c.width, c.height);
    if (series.length < 2) return;
    const t1 = series[series.length - 1][0], t0 = t1 - SPARK_SECONDS;
    let hi = 1;
    for (const [, v] of series) if (v !== null) hi = Math.max(hi, v);
    g.strokeStyle = colour; g.lineWidth = 1.5; g.beginPath();
    let started = false;
    for (const [t, v] of series) {
      if (v === null) { started = false; continue; }
      const x = (t - t0) / SPARK_SECONDS * c.width, y = c.height - 4 - v / hi * (c.height - 14);
      if (started) g.lineTo(x, y); else { g.moveTo(x, y); started = true; }
    }
    g.stroke();
    g.fillStyle = '#8a96a3'; g.font = '11px sans-serif'; g.fillText(String(Math.round(hi)), 2, 10);
  }
  function pushSpark(series, t, v) {
    series.push([t, v]);
    while (series.length && series[0][0] < t - SPARK_SECONDS) series.shift();
  }
  function banner(state, text) {
    $('banner').className = state;
    $('state').textContent = text;
    view.state = state;
  }
  const stateText = { tracking: 'TRACKING', weak: 'WEAK TRACKING', lost: 'TRACKING LOST', relocalised: 'RELOCALISED' };
  function clock(s) {
    const m = Math.floor(s / 60), r = Math.floor(s % 60);
    return m + ':' + String(r).padStart(2, '0');
  }

  // ---- the events ----
  const on = {
    begin(d) {
      reset();
      view.session = d.session;
      $('session').textContent = d.session + (d.live ? ' (live)' : ' (recording)');
      banner('waiting', 'starting');
      pathDirty = true;
      numbersDirty = true;
      invalidate(true);
    },
    frame(d) {
      latest = d;
      path.push({ index: d.index, time: d.time, state: d.state, t: d.t, q: d.q });
      view.frames = path.length;
      view.state = d.state;
      frustumBuf = null;
      pushSpark(spark.inliers, d.elapsed_s, d.inliers);
      pushSpark(spark.rmse, d.elapsed_s, d.icp_rmse_mm);
      pathDirty = true;
      numbersDirty = true;
      invalidate();
    },
    points(d) {
      keyframes.set(d.index, { t: d.t, q: d.q, xyz: d.xyz_mm, rgb: d.rgb });
      keyframeBuffer(keyframes.get(d.index));
      view.keyframes = keyframes.size;
      thinToBudget();
      numbersDirty = true;
      invalidate();
    },
    image(d) {
      $(d.kind === 'colour' ? 'colour' : 'depth').src = 'data:image/png;base64,' + d.png;
    },
    status(d) {
      $('disk').textContent = d.disk_free_mb === null ? '–' : (d.disk_free_mb / 1024).toFixed(1) + ' GB';
      $('error').textContent = d.last_error || '';
      if (!view.session && d.session) $('session').textContent = d.session;
      if (!latest && !view.ended) banner('waiting', d.state.replace(/_/g, ' '));
    },
    path(d) {
      path = d.frames;
      view.frames = path.length;
      if (path.length && !latest) latest = path[path.length - 1];
      pathDirty = true;
      numbersDirty = true;
      invalidate();
    },
    adjusted(d) {
      const poses = new Map();
      for (const p of d.poses) poses.set(p.index, M.pose(p.t, p.q));
      adjusted = { poses, path: d.poses, loops: d.loops };
      view.adjusted = true;
      banner('adjusted', 'ADJUSTED: ' + d.loops.length + ' loop edge' + (d.loops.length === 1 ? '' : 's'));
      pathDirty = true;
      invalidate(true);
    },
    end(d) {
      view.ended = true;
      if (d.error) {
        banner('lost', 'SESSION FAILED');
        $('error').textContent = d.error;
      } else if (!view.adjusted) {
        banner('ended', 'ENDED (' + d.ending + ')');
      }
      $('state').textContent += ' · ' + d.frames + ' frames';
      numbersDirty = true;
      invalidate(true);
    },
  };
  // The numbers, the banner, the sparklines and the path, redrawn with the map.
  let numbersDirty = false, pathDirty = false;
  function showNumbers() {
    numbersDirty = false;
    if (latest && latest.fps !== undefined) {
      if (!view.ended && !view.adjusted) banner(latest.state, stateText[latest.state] || latest.state);
      $('fps').textContent = latest.fps.toFixed(1);
      $('drops').textContent = latest.drops;
      $('elapsed').textContent = clock(latest.elapsed_s);
      $('method').textContent = latest.method;
    }
    $('frames').textContent = view.frames;
    $('keyframes').textContent = view.keyframes;
    $('points').textContent = view.points.toLocaleString('en');
    sparkline('inliers', spark.inliers, '#3fbf5f');
    sparkline('rmse', spark.rmse, '#f0b429');
  }

  function connect() {
    const source = new EventSource('/events' + (token ? '?token=' + encodeURIComponent(token) : ''));
    source.onopen = () => { $('connection').textContent = 'connected'; };
    source.onerror = () => { $('connection').textContent = 'disconnected: retrying (what is drawn stays)'; };
    // The server stops (its session is over): what is drawn stays.
    source.addEventListener('close', () => {
      source.close();
      view.closed = true;
      $('connection').textContent = 'the server has stopped: what is drawn stays';
    });
    for (const kind of Object.keys(on)) {
      source.addEventListener(kind, (e) => {
        view.events++;
        try { on[kind](JSON.parse(e.data)); } catch (err) { $('error').textContent = kind + ': ' + err; }
      });
    }
  }
  connect();

  // For checks: pixels that are not the background colour, drawn afresh
  // (the drawing buffer is not kept between frames).
  view.drawnPixels = function () {
    if (!gl) return 0;
    if (pathDirty) { pathDirty = false; rebuildPath(); }
    draw();
    const w = canvas.width, h = canvas.height, px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    let n = 0;
    for (let i = 0; i < px.length; i += 4) {
      if (Math.abs(px[i] - 20) > 6 || Math.abs(px[i + 1] - 23) > 6 || Math.abs(px[i + 2] - 28) > 6) n++;
    }
    return n;
  };
})();
