/*
 * volseg's own small point renderer (no dependencies, no build step).
 *
 *   const viewer = new PointViewer(canvas, { background: "#262a31", renderer: "auto" });
 *   viewer.setCloud(positions, n);   // Float32Array, x y z per point, centred near 0
 *   viewer.setColours(rgb);          // Uint8Array, r g b per point
 *   viewer.setPointSize(3);          // CSS pixels
 *
 * Two back ends draw the same picture:
 *   - WebGL 1: one gl.POINTS draw call, round sprites, depth test;
 *   - canvas 2D (where WebGL is missing, or with renderer: "2d"): the points are
 *     projected in JavaScript and written into an ImageData through a z-buffer.
 * Both draw every point in its exact colour (no lighting, no blending), so a label's
 * colour on screen is the colour of the labelled PLY.
 *
 * The camera orbits a target: yaw about the vertical (y) axis, pitch above the
 * horizon, distance; it starts at yaw 35°, pitch 25° (the `iso` view of preview.png).
 * Mouse: drag rotates, Shift+drag / right-drag / middle-drag pans, the wheel zooms.
 * Touch: one finger rotates, two fingers pinch-zoom and pan.  Keyboard (the canvas
 * is focusable): arrows rotate, Shift+arrows pan, + and − zoom, 0 or Home resets.
 * After each frame the canvas's data-frames attribute is incremented (tests wait on it).
 */
(function (global) {
  "use strict";

  const DEG = Math.PI / 180;
  const MAX_2D_POINTS = 400000; // the canvas fallback draws at most this many (a fixed subset)

  // ------------------------------------------------------------------ 4×4 matrices (column-major)

  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2);
    const nf = 1 / (near - far);
    return new Float32Array([
      f / aspect, 0, 0, 0,
      0, f, 0, 0,
      0, 0, (far + near) * nf, -1,
      0, 0, 2 * far * near * nf, 0,
    ]);
  }

  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function normalize(a) { const l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }

  function lookAt(eye, target, up) {
    const f = normalize(sub(target, eye));
    const s = normalize(cross(f, up));
    const u = cross(s, f);
    return new Float32Array([
      s[0], u[0], -f[0], 0,
      s[1], u[1], -f[1], 0,
      s[2], u[2], -f[2], 0,
      -dot(s, eye), -dot(u, eye), dot(f, eye), 1,
    ]);
  }

  function multiply(a, b) { // a · b
    const out = new Float32Array(16);
    for (let c = 0; c < 4; c++) {
      for (let r = 0; r < 4; r++) {
        let v = 0;
        for (let k = 0; k < 4; k++) v += a[k * 4 + r] * b[c * 4 + k];
        out[c * 4 + r] = v;
      }
    }
    return out;
  }

  function parseColour(hex) {
    const m = /^#?([0-9a-f]{2})([0-9a-f]{2})([0-9a-f]{2})$/i.exec(hex || "");
    return m ? [parseInt(m[1], 16), parseInt(m[2], 16), parseInt(m[3], 16)] : [38, 42, 49];
  }

  // ------------------------------------------------------------------ WebGL back end

  const VERTEX = `
attribute vec3 a_pos;
attribute vec3 a_col;
uniform mat4 u_mvp;
uniform float u_size;
varying vec3 v_col;
void main() {
  gl_Position = u_mvp * vec4(a_pos, 1.0);
  gl_PointSize = u_size;
  v_col = a_col;
}`;

  const FRAGMENT = `
#ifdef GL_FRAGMENT_PRECISION_HIGH
precision highp float;
#else
precision mediump float;
#endif
varying vec3 v_col;
void main() {
  vec2 c = gl_PointCoord - vec2(0.5);
  if (dot(c, c) > 0.25) discard;   // round points
  gl_FragColor = vec4(v_col, 1.0);
}`;

  class GLBackend {
    constructor(gl, background) {
      this.gl = gl;
      this.bg = background.map((v) => v / 255);
      this.n = 0;
      this.init();
    }

    init() {
      const gl = this.gl;
      const compile = (type, src) => {
        const sh = gl.createShader(type);
        gl.shaderSource(sh, src);
        gl.compileShader(sh);
        if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS) && !gl.isContextLost()) {
          throw new Error("shader: " + gl.getShaderInfoLog(sh));
        }
        return sh;
      };
      const prog = gl.createProgram();
      gl.attachShader(prog, compile(gl.VERTEX_SHADER, VERTEX));
      gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FRAGMENT));
      gl.linkProgram(prog);
      if (!gl.getProgramParameter(prog, gl.LINK_STATUS) && !gl.isContextLost()) {
        throw new Error("program: " + gl.getProgramInfoLog(prog));
      }
      this.prog = prog;
      this.aPos = gl.getAttribLocation(prog, "a_pos");
      this.aCol = gl.getAttribLocation(prog, "a_col");
      this.uMvp = gl.getUniformLocation(prog, "u_mvp");
      this.uSize = gl.getUniformLocation(prog, "u_size");
      this.posBuf = gl.createBuffer();
      this.colBuf = gl.createBuffer();
      const range = gl.getParameter(gl.ALIASED_POINT_SIZE_RANGE);
      this.maxSize = range ? range[1] : 64;
      gl.enable(gl.DEPTH_TEST);
      gl.depthFunc(gl.LEQUAL);
    }

    setPositions(pos, n) {
      const gl = this.gl;
      this.n = n;
      gl.bindBuffer(gl.ARRAY_BUFFER, this.posBuf);
      gl.bufferData(gl.ARRAY_BUFFER, pos, gl.STATIC_DRAW);
    }

    setColours(rgb) {
      const gl = this.gl;
      gl.bindBuffer(gl.ARRAY_BUFFER, this.colBuf);
      gl.bufferData(gl.ARRAY_BUFFER, rgb, gl.DYNAMIC_DRAW);
    }

    draw(mvp, sizePx, width, height) {
      const gl = this.gl;
      gl.viewport(0, 0, width, height);
      gl.clearColor(this.bg[0], this.bg[1], this.bg[2], 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      if (!this.n) return;
      gl.useProgram(this.prog);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.posBuf);
      gl.enableVertexAttribArray(this.aPos);
      gl.vertexAttribPointer(this.aPos, 3, gl.FLOAT, false, 0, 0);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.colBuf);
      gl.enableVertexAttribArray(this.aCol);
      gl.vertexAttribPointer(this.aCol, 3, gl.UNSIGNED_BYTE, true, 0, 0);
      gl.uniformMatrix4fv(this.uMvp, false, mvp);
      gl.uniform1f(this.uSize, Math.min(sizePx, this.maxSize));
      gl.drawArrays(gl.POINTS, 0, this.n);
    }
  }

  // ------------------------------------------------------------------ canvas-2D back end

  class CanvasBackend {
    constructor(ctx, background) {
      this.ctx = ctx;
      this.bg = background;
      this.n = 0;
      this.idx = null; // the subset drawn (all points when small enough)
      this.pos = null;
      this.rgb = null;
    }

    setPositions(pos, n) {
      this.pos = pos;
      this.n = n;
      if (n > MAX_2D_POINTS) {
        const step = n / MAX_2D_POINTS;
        this.idx = new Uint32Array(MAX_2D_POINTS);
        for (let i = 0; i < MAX_2D_POINTS; i++) this.idx[i] = Math.floor(i * step);
      } else {
        this.idx = null;
      }
    }

    setColours(rgb) { this.rgb = rgb; }

    draw(m, sizePx, width, height) {
      const ctx = this.ctx;
      if (!this.image || this.image.width !== width || this.image.height !== height) {
        this.image = ctx.createImageData(width, height);
        this.pixels = new Uint32Array(this.image.data.buffer);
        this.depth = new Float32Array(width * height);
      }
      const px = this.pixels, zb = this.depth;
      const bg = this.bg;
      const little = new Uint8Array(new Uint32Array([1]).buffer)[0] === 1;
      const pack = little
        ? (r, g, b) => ((255 << 24) | (b << 16) | (g << 8) | r) >>> 0
        : (r, g, b) => ((r << 24) | (g << 16) | (b << 8) | 255) >>> 0;
      px.fill(pack(bg[0], bg[1], bg[2]));
      zb.fill(Infinity);
      if (!this.n || !this.rgb) { ctx.putImageData(this.image, 0, 0); return; }
      // the disc of a point: offsets of the pixels within sizePx/2 of its centre
      const d = Math.max(1, Math.round(sizePx));
      const offs = [];
      const r2 = (d / 2) * (d / 2);
      for (let y = 0; y < d; y++) {
        for (let x = 0; x < d; x++) {
          const dx = x + 0.5 - d / 2, dy = y + 0.5 - d / 2;
          if (d <= 2 || dx * dx + dy * dy <= r2) offs.push([x - Math.floor(d / 2), y - Math.floor(d / 2)]);
        }
      }
      const pos = this.pos, rgb = this.rgb, idx = this.idx;
      const count = idx ? idx.length : this.n;
      for (let j = 0; j < count; j++) {
        const i = idx ? idx[j] : j;
        const x = pos[3 * i], y = pos[3 * i + 1], z = pos[3 * i + 2];
        const w = m[3] * x + m[7] * y + m[11] * z + m[15];
        if (w <= 0) continue;
        const cz = (m[2] * x + m[6] * y + m[10] * z + m[14]) / w;
        if (cz < -1 || cz > 1) continue;
        const cx = (m[0] * x + m[4] * y + m[8] * z + m[12]) / w;
        const cy = (m[1] * x + m[5] * y + m[9] * z + m[13]) / w;
        const sx = Math.floor((cx + 1) * 0.5 * width);
        const sy = Math.floor((1 - cy) * 0.5 * height);
        if (sx < -d || sy < -d || sx > width + d || sy > height + d) continue;
        const colour = pack(rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]);
        for (let k = 0; k < offs.length; k++) {
          const X = sx + offs[k][0], Y = sy + offs[k][1];
          if (X < 0 || Y < 0 || X >= width || Y >= height) continue;
          const p = Y * width + X;
          if (cz < zb[p]) { zb[p] = cz; px[p] = colour; }
        }
      }
      ctx.putImageData(this.image, 0, 0);
    }
  }

  // ------------------------------------------------------------------ the viewer

  class PointViewer {
    constructor(canvas, options = {}) {
      this.canvas = canvas;
      this.background = parseColour(options.background);
      this.pointSize = options.pointSize || 3;
      this.fov = 35 * DEG;
      this.n = 0;
      this.radius = 1;
      this.centre = [0, 0, 0];
      this.frames = 0;
      this.pending = false;
      this.backend = null;
      if (options.renderer !== "2d") {
        let gl = null;
        try {
          gl = canvas.getContext("webgl", { antialias: false, preserveDrawingBuffer: true })
            || canvas.getContext("experimental-webgl", { antialias: false, preserveDrawingBuffer: true });
        } catch (e) {
          gl = null;
        }
        if (gl) {
          try {
            this.backend = new GLBackend(gl, this.background);
            this.renderer = "webgl";
            canvas.addEventListener("webglcontextlost", (e) => e.preventDefault());
            canvas.addEventListener("webglcontextrestored", () => {
              this.backend.init();
              if (this.positions) this.backend.setPositions(this.positions, this.n);
              if (this.colours) this.backend.setColours(this.colours);
              this.requestDraw();
            });
          } catch (e) {
            // a broken driver: this canvas keeps its WebGL context, so a fresh one (same id) takes 2D
            this.backend = null;
            this.failure = String(e && e.message ? e.message : e);
            const fresh = canvas.cloneNode(false);
            canvas.replaceWith(fresh);
            this.canvas = canvas = fresh;
          }
        }
      }
      if (!this.backend) {
        const ctx = canvas.getContext("2d");
        if (ctx) {
          this.backend = new CanvasBackend(ctx, this.background);
          this.renderer = "2d";
        }
      }
      if (!this.backend) this.renderer = "none";
      canvas.dataset.renderer = this.renderer;
      this.resetView(false);
      this.bindEvents();
      if (typeof ResizeObserver !== "undefined") {
        new ResizeObserver(() => this.requestDraw()).observe(canvas);
      } else {
        global.addEventListener("resize", () => this.requestDraw());
      }
    }

    /** Positions (Float32Array, 3 per point); the view is reset to frame them. */
    setCloud(positions, n) {
      this.positions = positions;
      this.n = n;
      let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
      for (let i = 0; i < n; i++) {
        for (let a = 0; a < 3; a++) {
          const v = positions[3 * i + a];
          if (v < lo[a]) lo[a] = v;
          if (v > hi[a]) hi[a] = v;
        }
      }
      if (!n) { lo = [-1, -1, -1]; hi = [1, 1, 1]; }
      this.lo = lo;
      this.hi = hi;
      this.centre = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
      this.radius = Math.max(Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2, 1e-9);
      if (this.backend) this.backend.setPositions(positions, n);
      this.resetView();
    }

    /** Colours (Uint8Array, r g b per point). */
    setColours(rgb) {
      this.colours = rgb;
      if (this.backend) this.backend.setColours(rgb);
      this.requestDraw();
    }

    setPointSize(px) { this.pointSize = Math.max(0.5, +px || 1); this.requestDraw(); }

    resetView(draw = true) {
      this.yaw = 35 * DEG;
      this.pitch = 25 * DEG;
      this.target = this.centre.slice();
      this.distance = this.fitDistance();
      if (draw) this.requestDraw();
    }

    /** The distance at which the bounding box's eight corners just fit the view (with a margin). */
    fitDistance() {
      const tanY = Math.tan(this.fov / 2), tanX = tanY * this.aspect();
      if (!this.lo) return this.radius / Math.sin(this.fov / 2);
      this.distance = 1;
      const { right, up } = this.axes();
      const towardEye = cross(right, up);
      let need = 0;
      for (let c = 0; c < 8; c++) {
        const p = [c & 1 ? this.hi[0] : this.lo[0], c & 2 ? this.hi[1] : this.lo[1], c & 4 ? this.hi[2] : this.lo[2]];
        const r = sub(p, this.target);
        const z = dot(r, towardEye);
        need = Math.max(need, z + Math.abs(dot(r, right)) / tanX, z + Math.abs(dot(r, up)) / tanY);
      }
      return Math.max(need * 1.08, this.radius * 0.1);
    }

    aspect() {
      const w = this.canvas.clientWidth || this.canvas.width || 1;
      const h = this.canvas.clientHeight || this.canvas.height || 1;
      return w / h;
    }

    orbit(dYaw, dPitch) {
      this.yaw += dYaw;
      this.pitch = Math.max(-89 * DEG, Math.min(89 * DEG, this.pitch + dPitch));
      this.requestDraw();
    }

    /** Move the target by (dx, dy) CSS pixels of the screen. */
    pan(dx, dy) {
      const { right, up } = this.axes();
      const h = this.canvas.clientHeight || 1;
      const perPixel = (2 * this.distance * Math.tan(this.fov / 2)) / h;
      for (let a = 0; a < 3; a++) this.target[a] += (-dx * right[a] + dy * up[a]) * perPixel;
      this.requestDraw();
    }

    zoomBy(factor) {
      this.distance = Math.max(this.radius * 0.02, Math.min(this.radius * 60, this.distance * factor));
      this.requestDraw();
    }

    eye() {
      const cp = Math.cos(this.pitch);
      const d = [cp * Math.sin(this.yaw), Math.sin(this.pitch), cp * Math.cos(this.yaw)];
      return [this.target[0] + d[0] * this.distance, this.target[1] + d[1] * this.distance, this.target[2] + d[2] * this.distance];
    }

    axes() {
      const f = normalize(sub(this.target, this.eye()));
      const right = normalize(cross(f, [0, 1, 0]));
      return { right, up: cross(right, f) };
    }

    requestDraw() {
      if (this.pending) return;
      this.pending = true;
      global.requestAnimationFrame(() => { this.pending = false; this.draw(); });
    }

    draw() {
      if (!this.backend) return;
      const dpr = global.devicePixelRatio || 1;
      const canvas = this.canvas;
      const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
      const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      // near/far planes hug the cloud, so the depth buffer keeps its precision
      const near = Math.max(this.distance - 2 * this.radius, this.radius * 1e-3);
      const far = this.distance + 2 * this.radius;
      const proj = perspective(this.fov, w / h, near, far);
      const view = lookAt(this.eye(), this.target, [0, 1, 0]);
      this.backend.draw(multiply(proj, view), this.pointSize * dpr, w, h);
      this.frames += 1;
      canvas.dataset.frames = String(this.frames);
    }

    // ---------------------------------------------------------------- input

    bindEvents() {
      const c = this.canvas;
      const pointers = new Map();
      let mode = null, pinch = null;
      c.addEventListener("contextmenu", (e) => e.preventDefault());
      c.addEventListener("pointerdown", (e) => {
        c.setPointerCapture(e.pointerId);
        pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
        mode = e.button === 1 || e.button === 2 || e.shiftKey ? "pan" : "orbit";
        pinch = null;
      });
      const end = (e) => { pointers.delete(e.pointerId); pinch = null; };
      c.addEventListener("pointerup", end);
      c.addEventListener("pointercancel", end);
      c.addEventListener("pointermove", (e) => {
        const p = pointers.get(e.pointerId);
        if (!p) return;
        const dx = e.clientX - p.x, dy = e.clientY - p.y;
        p.x = e.clientX; p.y = e.clientY;
        if (pointers.size === 1) {
          if (mode === "pan") this.pan(dx, dy);
          else this.orbit(-dx * 0.01, dy * 0.01);
        } else if (pointers.size === 2) {
          const [a, b] = [...pointers.values()];
          const dist = Math.hypot(a.x - b.x, a.y - b.y);
          const mid = { x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 };
          if (pinch) {
            if (dist > 0 && pinch.dist > 0) this.zoomBy(pinch.dist / dist);
            this.pan(mid.x - pinch.mid.x, mid.y - pinch.mid.y);
          }
          pinch = { dist, mid };
        }
      });
      c.addEventListener("wheel", (e) => {
        e.preventDefault();
        const unit = e.deltaMode === 1 ? 16 : e.deltaMode === 2 ? 400 : 1;
        this.zoomBy(Math.exp(e.deltaY * unit * 0.0015));
      }, { passive: false });
      c.addEventListener("dblclick", () => this.resetView());
      c.addEventListener("keydown", (e) => {
        const step = 5 * DEG, px = 20;
        let handled = true;
        switch (e.key) {
          case "ArrowLeft": if (e.shiftKey) this.pan(-px, 0); else this.orbit(step, 0); break;
          case "ArrowRight": if (e.shiftKey) this.pan(px, 0); else this.orbit(-step, 0); break;
          case "ArrowUp": if (e.shiftKey) this.pan(0, -px); else this.orbit(0, step); break;
          case "ArrowDown": if (e.shiftKey) this.pan(0, px); else this.orbit(0, -step); break;
          case "+": case "=": this.zoomBy(1 / 1.15); break;
          case "-": case "_": this.zoomBy(1.15); break;
          case "0": case "Home": this.resetView(); break;
          default: handled = false;
        }
        if (handled) e.preventDefault();
      });
    }
  }

  global.PointViewer = PointViewer;
})(window);
