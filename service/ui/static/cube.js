// A cube drawn on a 2D canvas from a quaternion [w, x, y, z]: the page's 3D view and the
// per-stage orientation sketches. Plain canvas, no WebGL: it must draw in any browser,
// headless ones included, with nothing downloaded.
"use strict";

(function () {
  // Body faces, coloured by the axis they face (as in the legend): +x red, +y green, +z blue;
  // the negative faces are pale versions, so a half turn is visible.
  const FACES = [
    { axis: 0, sign: 1, rgb: [214, 72, 66] }, { axis: 0, sign: -1, rgb: [240, 180, 176] },
    { axis: 1, sign: 1, rgb: [64, 160, 72] }, { axis: 1, sign: -1, rgb: [182, 222, 184] },
    { axis: 2, sign: 1, rgb: [58, 118, 214] }, { axis: 2, sign: -1, rgb: [180, 202, 240] },
  ];
  const AXIS_RGB = ["#c0392b", "#2e8b3a", "#2c64c0"];

  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
    a[0] * b[1] - a[1] * b[0]];
  const unit = (v) => { const n = Math.hypot(v[0], v[1], v[2]) || 1; return v.map((x) => x / n); };

  // Orthographic camera looking at the origin from +x+y+z, z up: identity shows +x, +y, +z.
  const EYE = unit([1.0, 0.8, 0.7]);
  const RIGHT = unit(cross([-EYE[0], -EYE[1], -EYE[2]], [0, 0, 1]));
  const UP = cross(RIGHT, [-EYE[0], -EYE[1], -EYE[2]]);
  const LIGHT = unit([0.6, 0.2, 1.0]);

  function normQuat(q) {
    const n = Math.hypot(q[0], q[1], q[2], q[3]);
    return n > 0 ? q.map((x) => x / n) : [1, 0, 0, 0];
  }

  // v' = v + 2w (u x v) + 2 u x (u x v), for the unit quaternion q = [w, u].
  function rotate(q, v) {
    const u = [q[1], q[2], q[3]];
    const t = cross(u, v).map((x) => 2 * x);
    const ut = cross(u, t);
    return [v[0] + q[0] * t[0] + ut[0], v[1] + q[0] * t[1] + ut[1], v[2] + q[0] * t[2] + ut[2]];
  }

  function faceCorners(axis, sign) {
    const j = (axis + 1) % 3, k = (axis + 2) % 3;
    return [[-1, -1], [1, -1], [1, 1], [-1, 1]].map(([a, b]) => {
      const v = [0, 0, 0];
      v[axis] = sign; v[j] = a; v[k] = b;
      return v;
    });
  }

  const CORNERS = [];
  for (const x of [-1, 1]) for (const y of [-1, 1]) for (const z of [-1, 1]) CORNERS.push([x, y, z]);
  const EDGES = [];
  CORNERS.forEach((a, i) => CORNERS.forEach((b, k) => {
    if (k > i && a.filter((x, n) => x !== b[n]).length === 1) EDGES.push([a, b]);
  }));

  function projector(canvas, scale) {
    const cx = canvas.width / 2, cy = canvas.height / 2, s = canvas.width * scale;
    return (p) => [cx + s * dot(p, RIGHT), cy - s * dot(p, UP)];
  }

  function line(ctx, a, b) { ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke(); }

  // opts: q (the cube, or null), goal (a wireframe cube, or null), axis (a stage's rotation axis,
  // drawn as an arrow), axisName ('x', 'y', 'z' picks its colour), worldAxes (bool).
  function draw(canvas, opts) {
    const ctx = canvas.getContext("2d");
    const small = canvas.width < 120;
    const P = projector(canvas, small ? 0.2 : 0.19);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.lineCap = "round";

    if (opts.worldAxes !== false) {
      const o = P([0, 0, 0]);
      ctx.lineWidth = 1;
      ["x", "y", "z"].forEach((name, i) => {
        const tip = [0, 0, 0]; tip[i] = 2.1;
        ctx.strokeStyle = AXIS_RGB[i]; ctx.globalAlpha = 0.45;
        line(ctx, o, P(tip));
        ctx.globalAlpha = 1;
        if (!small) {
          const at = P(tip.map((x) => x * 1.08));
          ctx.fillStyle = AXIS_RGB[i]; ctx.font = "12px sans-serif";
          ctx.fillText(name, at[0] - 3, at[1] + 4);
        }
      });
    }

    if (opts.q) {
      const q = normQuat(opts.q);
      for (const f of FACES) {
        const n = [0, 0, 0]; n[f.axis] = f.sign;
        const nw = rotate(q, n);
        if (dot(nw, EYE) <= 1e-9) continue;  // back face: a convex body needs no depth sort
        const shade = 0.6 + 0.4 * Math.max(0, dot(nw, LIGHT));
        const pts = faceCorners(f.axis, f.sign).map((v) => P(rotate(q, v)));
        ctx.beginPath();
        pts.forEach((p, i) => (i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])));
        ctx.closePath();
        ctx.fillStyle = `rgb(${f.rgb.map((c) => Math.round(c * shade)).join(",")})`;
        ctx.fill();
        ctx.strokeStyle = "rgba(0,0,0,0.55)"; ctx.lineWidth = 1; ctx.stroke();
      }
    }

    if (opts.goal) {
      const g = normQuat(opts.goal);
      ctx.setLineDash(small ? [2, 2] : [4, 3]);
      ctx.strokeStyle = "#222"; ctx.lineWidth = small ? 1 : 1.5;
      for (const [a, b] of EDGES) line(ctx, P(rotate(g, a)), P(rotate(g, b)));
      ctx.setLineDash([]);
    }

    if (opts.axis) {
      const a = unit(opts.axis);
      const colour = AXIS_RGB["xyz".indexOf(opts.axisName)] || "#444";
      const tail = P(a.map((x) => -x * 1.9)), tip = P(a.map((x) => x * 1.9));
      ctx.strokeStyle = colour; ctx.fillStyle = colour; ctx.lineWidth = small ? 2 : 2.5;
      line(ctx, tail, tip);
      const ang = Math.atan2(tip[1] - tail[1], tip[0] - tail[0]), h = small ? 6 : 9;
      ctx.beginPath();
      ctx.moveTo(tip[0], tip[1]);
      ctx.lineTo(tip[0] - h * Math.cos(ang - 0.45), tip[1] - h * Math.sin(ang - 0.45));
      ctx.lineTo(tip[0] - h * Math.cos(ang + 0.45), tip[1] - h * Math.sin(ang + 0.45));
      ctx.closePath(); ctx.fill();
    }
  }

  window.Cube = { draw, rotate, normQuat };
})();
