/* softarm report viewer: a replay of each run's arm in 3-D, drawn on a 2-D canvas.
 *
 * Data: the JSON in <script id="softarm-viewer-data">, written by softarm.io.reports. Every
 * point was computed in Python with softarm's own PCC forward kinematics; this file only
 * projects and draws them. Per run and frame: nxi backbone points, each with the three
 * actuator points around it (int16 in 0.1 mm, delta-coded along the frames as zigzag varints:
 * `decode`); the disks are rebuilt from these
 * (the actuators give the disk's frame). An N-section arm (spec.sections = N, default 1)
 * has N * nxi points per frame, section by section from the base, and its actuator and disk
 * radii per section (a number or a list of N). Base frame: +z points down along gravity, so
 * the canvas' downward y is +z when the view is level.
 *
 * No network, no dependencies. Licence: MIT, as softarm.
 */
(function () {
  "use strict";

  var ACT_COLORS = ["#ff7f0e", "#2ca02c", "#9467bd"];
  var SPEEDS = [0.25, 0.5, 1, 2];

  // inverse of softarm.io.reports._int16_b64: base64 of zigzag LEB128 varints, the int16 values
  // delta-coded along the n frames; returns value * scale, (n, m) flattened
  function decode(b64, scale, n) {
    var bin = atob(b64), len = bin.length, vals = new Int32Array(len), count = 0;
    for (var i = 0; i < len;) {
      var z = 0, shift = 0, b;
      do { b = bin.charCodeAt(i++); z |= (b & 0x7f) << shift; shift += 7; } while (b & 0x80);
      vals[count++] = (z >>> 1) ^ -(z & 1);
    }
    var m = count / n, out = new Float32Array(count);
    for (var k = 0; k < count; k++) {
      if (k >= m) { vals[k] += vals[k - m]; }
      out[k] = vals[k] * scale;
    }
    return out;
  }

  function el(tag, attrs, text) {
    var e = document.createElement(tag);
    for (var k in attrs) { if (Object.prototype.hasOwnProperty.call(attrs, k)) { e.setAttribute(k, attrs[k]); } }
    if (text !== undefined) { e.textContent = text; }
    return e;
  }

  function perSection(v, s) { return Array.isArray(v) ? v[s] : v; }

  function Run(spec, nxi) {
    this.spec = spec;
    this.n = spec.n;
    this.nxi = nxi;
    this.nsec = spec.sections || 1;
    this.npt = nxi * this.nsec;                       // backbone points of all sections
    this.pts = decode(spec.pts, 0.1, this.n);                 // (n, nsec * nxi, 4, 3) [mm]
    this.des = spec.des ? decode(spec.des, 0.1, this.n) : null;   // (n, 3) [mm]
    this.pay = spec.pay ? decode(spec.pay, 0.1, this.n) : null;   // (n, 2, 3): attachment, payload
    this.err = spec.err ? decode(spec.err, 0.01, this.n) : null;  // (n, 2): task, actuator [mm]
  }
  Run.prototype.point = function (k, j, m) {          // frame k, backbone index j, m = 0 backbone, 1..3 actuators
    var o = ((k * this.npt + j) * 4 + m) * 3;
    return [this.pts[o], this.pts[o + 1], this.pts[o + 2]];
  };
  Run.prototype.tip = function (k) { return this.point(k, this.npt - 1, 0); };

  function Group(root, spec, data) {
    var self = this;
    this.spec = spec;
    this.step = spec.step;
    this.runs = spec.runs.map(function (r) { return new Run(r, data.nxi); });
    this.nmax = Math.max.apply(null, this.runs.map(function (r) { return r.n; }));
    this.k = 0;
    this.view = {az: -0.9, el: 0.35};
    this.zoom = 1;
    this.playing = false;
    this.speed = 1;
    this.diskIdx = data.disks;

    // extent: the largest distance of any point from the centre, so orbiting never clips
    var zmin = Infinity, zmax = -Infinity;
    this.runs.forEach(function (r) {
      for (var i = 2; i < r.pts.length; i += 3) { zmin = Math.min(zmin, r.pts[i]); zmax = Math.max(zmax, r.pts[i]); }
      if (r.pay) { for (var p = 2; p < r.pay.length; p += 3) { zmin = Math.min(zmin, r.pay[p]); zmax = Math.max(zmax, r.pay[p]); } }
    });
    this.center = [0, 0, (zmin + zmax) / 2];
    var rad = 1;
    this.runs.forEach(function (r) {
      var arrays = [r.pts].concat(r.pay ? [r.pay] : []).concat(r.des ? [r.des] : []);
      arrays.forEach(function (a) {
        for (var i = 0; i < a.length; i += 3) {
          var dz = a[i + 2] - self.center[2];
          rad = Math.max(rad, Math.sqrt(a[i] * a[i] + a[i + 1] * a[i + 1] + dz * dz));
        }
      });
      for (var s = 0; s < r.nsec; s++) {
        rad = Math.max(rad, perSection(r.spec.disk_radius_mm, s) + Math.abs(self.center[2]));
      }
    });
    this.radius = rad * 1.08;

    // ---- DOM: controls, then one panel per run side by side
    var controls = el("div", {"class": "sv-controls"});
    this.button = el("button", {"type": "button", "class": "sv-play"}, "\u25B6 play");
    this.slider = el("input", {"type": "range", "min": "0", "max": String(this.nmax - 1), "value": "0", "step": "1", "class": "sv-slider", "aria-label": "time"});
    this.clock = el("span", {"class": "sv-clock"});
    var speed = el("select", {"class": "sv-speed", "aria-label": "speed"});
    SPEEDS.forEach(function (s) {
      var o = el("option", {"value": String(s)}, s === 1 ? "real time" : s + "\u00D7");
      if (s === 1) { o.selected = true; }
      speed.appendChild(o);
    });
    var reset = el("button", {"type": "button", "class": "sv-reset"}, "reset view");
    controls.appendChild(this.button);
    controls.appendChild(this.slider);
    controls.appendChild(this.clock);
    controls.appendChild(speed);
    controls.appendChild(reset);
    root.appendChild(controls);
    var row = el("div", {"class": "sv-row"});
    this.panels = this.runs.map(function (r) {
      var panel = el("div", {"class": "sv-panel"});
      var canvas = el("canvas", {"class": "sv-canvas", "width": "480", "height": "480"});
      var cap = el("div", {"class": "sv-caption"});
      panel.appendChild(canvas);
      panel.appendChild(cap);
      row.appendChild(panel);
      self.attachOrbit(canvas);
      return {run: r, canvas: canvas, caption: cap};
    });
    root.appendChild(row);
    var both = this.runs.length > 1 ? " (the views turn together)" : "";
    root.appendChild(el("div", {"class": "sv-hint"}, "Drag a view to orbit and scroll to zoom" + both + "; the slider scrubs the run time. " +
      "Base frame: +z points down along gravity (blue axis); the dashed black curve is the desired path."));

    this.button.addEventListener("click", function () { self.toggle(); });
    this.slider.addEventListener("input", function () { self.pause(); self.show(parseInt(self.slider.value, 10)); });
    speed.addEventListener("change", function () { self.speed = parseFloat(speed.value); if (self.playing) { self.pause(); self.play(); } });
    reset.addEventListener("click", function () { self.view = {az: -0.9, el: 0.35}; self.zoom = 1; self.draw(); });
    this.resize();
    this.show(0);
  }

  Group.prototype.resize = function () {
    var dpr = window.devicePixelRatio || 1;
    this.panels.forEach(function (p) {
      var css = 480;
      p.canvas.style.width = css + "px";
      p.canvas.style.height = css + "px";
      p.canvas.width = Math.round(css * dpr);
      p.canvas.height = Math.round(css * dpr);
    });
  };

  Group.prototype.attachOrbit = function (canvas) {
    var self = this, last = null;
    canvas.addEventListener("pointerdown", function (ev) { last = [ev.clientX, ev.clientY]; if (canvas.setPointerCapture) { canvas.setPointerCapture(ev.pointerId); } });
    canvas.addEventListener("pointermove", function (ev) {
      if (!last) { return; }
      self.view.az -= (ev.clientX - last[0]) * 0.01;
      self.view.el = Math.max(-1.5, Math.min(1.5, self.view.el + (ev.clientY - last[1]) * 0.01));
      last = [ev.clientX, ev.clientY];
      self.draw();
    });
    canvas.addEventListener("wheel", function (ev) {
      ev.preventDefault();
      self.zoom = Math.max(0.5, Math.min(6, self.zoom * Math.exp(-ev.deltaY * 0.001)));
      self.draw();
    }, {passive: false});
    var end = function () { last = null; };
    canvas.addEventListener("pointerup", end);
    canvas.addEventListener("pointercancel", end);
  };

  Group.prototype.toggle = function () { if (this.playing) { this.pause(); } else { this.play(); } };

  Group.prototype.play = function () {
    var self = this;
    if (this.k >= this.nmax - 1) { this.k = 0; }
    this.playing = true;
    this.button.textContent = "\u275A\u275A pause";
    var wall0 = null, k0 = this.k;
    var tick = function (now) {
      if (!self.playing) { return; }
      if (wall0 === null) { wall0 = now; }
      var k = k0 + Math.floor((now - wall0) / 1000 * self.speed / self.step);
      if (k >= self.nmax - 1) { self.show(self.nmax - 1); self.pause(); return; }
      if (k !== self.k) { self.show(k); }
      window.requestAnimationFrame(tick);
    };
    window.requestAnimationFrame(tick);
  };

  Group.prototype.pause = function () {
    this.playing = false;
    this.button.textContent = "\u25B6 play";
  };

  Group.prototype.show = function (k) {
    this.k = Math.max(0, Math.min(this.nmax - 1, k));
    this.slider.value = String(this.k);
    var t = this.k * this.step, T = (this.nmax - 1) * this.step;
    this.clock.textContent = "t = " + t.toFixed(2) + " s / " + T.toFixed(1) + " s";
    this.draw();
  };

  Group.prototype.project = function (p, geom) {
    var ca = Math.cos(this.view.az), sa = Math.sin(this.view.az);
    var ce = Math.cos(this.view.el), se = Math.sin(this.view.el);
    var x = p[0] - this.center[0], y = p[1] - this.center[1], z = p[2] - this.center[2];
    var u = x * ca + y * sa;
    var w = -x * sa + y * ca;
    var v = z * ce - w * se;      // canvas y grows downward, like +z
    return [geom.cx + geom.s * u, geom.cy + geom.s * v];
  };

  Group.prototype.draw = function () {
    var self = this;
    this.panels.forEach(function (p) { self.drawPanel(p); });
  };

  function polyline(ctx, pts) {
    ctx.beginPath();
    for (var i = 0; i < pts.length; i++) { if (i === 0) { ctx.moveTo(pts[i][0], pts[i][1]); } else { ctx.lineTo(pts[i][0], pts[i][1]); } }
    ctx.stroke();
  }

  Group.prototype.drawPanel = function (panel) {
    var r = panel.run, ctx = panel.canvas.getContext("2d");
    var W = panel.canvas.width, H = panel.canvas.height, dpr = W / 480;
    var geom = {cx: W / 2, cy: H / 2, s: this.zoom * 0.47 * Math.min(W, H) / this.radius};
    var self = this;
    var P = function (q) { return self.project(q, geom); };
    var k = Math.min(this.k, r.n - 1);
    ctx.save();
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, W, H);
    ctx.lineCap = "round";
    ctx.lineJoin = "round";

    // orientation gizmo in the lower left corner: x red, y green, +z (down, gravity) blue
    var gz = {cx: 0, cy: 0, s: 1}, O = [42 * dpr, H - 42 * dpr], GL = 28 * dpr;
    var c0 = this.project(this.center, gz);
    [[[1, 0, 0], "#d62728", "x"], [[0, 1, 0], "#2ca02c", "y"], [[0, 0, 1], "#1f77b4", "+z (gravity)"]].forEach(function (a) {
      var e = self.project([self.center[0] + a[0][0], self.center[1] + a[0][1], self.center[2] + a[0][2]], gz);
      var tip = [O[0] + GL * (e[0] - c0[0]), O[1] + GL * (e[1] - c0[1])];
      ctx.strokeStyle = a[1];
      ctx.lineWidth = 2 * dpr;
      polyline(ctx, [O, tip]);
      ctx.fillStyle = a[1];
      ctx.font = (11 * dpr) + "px sans-serif";
      ctx.fillText(a[2], tip[0] + 3 * dpr, tip[1] + 4 * dpr);
    });

    // desired path (whole run), dashed
    if (r.des) {
      var dp = [];
      for (var i = 0; i < r.n; i++) { dp.push(P([r.des[3 * i], r.des[3 * i + 1], r.des[3 * i + 2]])); }
      ctx.strokeStyle = "rgba(0,0,0,0.7)";
      ctx.lineWidth = 1 * dpr;
      ctx.setLineDash([5 * dpr, 4 * dpr]);
      polyline(ctx, dp);
      ctx.setLineDash([]);
    }
    // the tip's trail up to now
    var trail = [];
    for (var f = 0; f <= k; f++) { trail.push(P(r.tip(f))); }
    ctx.strokeStyle = r.spec.color;
    ctx.globalAlpha = 0.75;
    ctx.lineWidth = 1.2 * dpr;
    polyline(ctx, trail);
    ctx.globalAlpha = 1;

    // disks, rebuilt from the backbone point and two actuator points (the disk's frame)
    ctx.strokeStyle = "#595959";
    for (var sec = 0; sec < r.nsec; sec++) {
    var rad = perSection(r.spec.actuator_radius_mm, sec), rd = perSection(r.spec.disk_radius_mm, sec);
    var j0 = sec * r.nxi;
    this.diskIdx.forEach(function (jd, n) {
      var j = j0 + jd;
      var c = r.point(k, j, 0), a1 = r.point(k, j, 1), a2 = r.point(k, j, 2);
      var e1 = [(a1[0] - c[0]) / rad, (a1[1] - c[1]) / rad, (a1[2] - c[2]) / rad];
      var q2 = [(a2[0] - c[0]) / rad, (a2[1] - c[1]) / rad, (a2[2] - c[2]) / rad];
      var e2 = [0, 1, 2].map(function (i) { return (q2[i] + 0.5 * e1[i]) / (Math.sqrt(3) / 2); });
      var ring = [];
      for (var s = 0; s <= 36; s++) {
        var ang = 2 * Math.PI * s / 36, cs = Math.cos(ang) * rd, sn = Math.sin(ang) * rd;
        ring.push(P([c[0] + cs * e1[0] + sn * e2[0], c[1] + cs * e1[1] + sn * e2[1], c[2] + cs * e1[2] + sn * e2[2]]));
      }
      ctx.lineWidth = (n === 0 && jd === 0 && sec === 0 ? 2.6 : 1.4) * dpr;
      polyline(ctx, ring);
    });
    }
    // actuators and backbone, section by section (each section's actuators end at its plate)
    for (var sc = 0; sc < r.nsec; sc++) {
      var b0 = sc * r.nxi;
      for (var m = 1; m <= 3; m++) {
        var line = [];
        for (var j = 0; j < r.nxi; j++) { line.push(P(r.point(k, b0 + j, m))); }
        ctx.strokeStyle = ACT_COLORS[m - 1];
        ctx.lineWidth = 2.4 * dpr;
        polyline(ctx, line);
      }
    }
    var bb = [];
    for (var jj = 0; jj < r.npt; jj++) { bb.push(P(r.point(k, jj, 0))); }
    ctx.strokeStyle = "#000000";
    ctx.lineWidth = 3.2 * dpr;
    polyline(ctx, bb);

    // payload on its string
    if (r.pay) {
      var at = P([r.pay[6 * k], r.pay[6 * k + 1], r.pay[6 * k + 2]]);
      var pp = P([r.pay[6 * k + 3], r.pay[6 * k + 4], r.pay[6 * k + 5]]);
      ctx.strokeStyle = "#1a1a1a";
      ctx.lineWidth = 1 * dpr;
      polyline(ctx, [at, pp]);
      ctx.fillStyle = "#8b4513";
      ctx.beginPath();
      ctx.arc(pp[0], pp[1], (4 + 8 * Math.min(r.spec.payload_kg, 1)) * dpr, 0, 2 * Math.PI);
      ctx.fill();
    }
    // the tip and where it should be
    var tp = P(r.tip(k));
    ctx.fillStyle = r.spec.color;
    ctx.beginPath();
    ctx.arc(tp[0], tp[1], 4 * dpr, 0, 2 * Math.PI);
    ctx.fill();
    if (r.des) {
      var g = P([r.des[3 * k], r.des[3 * k + 1], r.des[3 * k + 2]]), d = 5 * dpr;
      ctx.strokeStyle = "#000000";
      ctx.lineWidth = 2 * dpr;
      polyline(ctx, [[g[0] - d, g[1] - d], [g[0] + d, g[1] + d]]);
      polyline(ctx, [[g[0] - d, g[1] + d], [g[0] + d, g[1] - d]]);
    }
    // label
    ctx.fillStyle = r.spec.color;
    ctx.font = "bold " + (14 * dpr) + "px sans-serif";
    ctx.fillText(r.spec.label, 8 * dpr, 20 * dpr);
    ctx.restore();

    var t = k * this.step, text = r.spec.label + ": t = " + t.toFixed(2) + " s";
    if (r.err) { text += ", task error " + r.err[2 * k].toFixed(1) + " mm, actuator error " + r.err[2 * k + 1].toFixed(1) + " mm"; }
    if (this.k > r.n - 1) { text += " (run ended at " + ((r.n - 1) * this.step).toFixed(2) + " s: " + r.spec.message + ")"; }
    panel.caption.textContent = text;
  };

  function start() {
    var node = document.getElementById("softarm-viewer-data");
    if (!node) { return; }
    var data = JSON.parse(node.textContent);
    var roots = document.querySelectorAll(".softarm-viewer");
    window.softarmViewers = [];
    for (var i = 0; i < roots.length; i++) {
      var idx = parseInt(roots[i].getAttribute("data-group"), 10);
      window.softarmViewers.push(new Group(roots[i], data.groups[idx], data));
    }
  }
  if (document.readyState === "loading") { document.addEventListener("DOMContentLoaded", start); } else { start(); }
}());
