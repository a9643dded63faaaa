// Drawing a pose over the image: the object's projected silhouette and outline (from the service's coarse
// mesh) and its axes. Frames as docs/conventions.md states them:
//   * frame "camera" (K given): X_cam = R·X + t, pixels = K·X_cam / z (perspective, the image's own camera);
//   * frame "crop" (no K): R is the pose seen by a virtual camera looking through the box centre, with no
//     depth, so the object is drawn orthographically at the box centre, scaled so its outline fits the box.

const AXIS_COLOURS = ["#e53935", "#43a047", "#1e88e5"]; // x, y, z: red, green, blue
const OUTLINE_COLOUR = "#ffeb3b";
const FILL_COLOUR = "#00e5ff";

// Edge → the (up to two) faces beside it, computed once per coarse mesh.
export function meshEdges(faces) {
  const byEdge = new Map();
  faces.forEach(([a, b, c], face) => {
    for (const [i, j] of [[a, b], [b, c], [c, a]]) {
      const key = i < j ? `${i},${j}` : `${j},${i}`;
      const entry = byEdge.get(key);
      if (entry) { if (entry.length < 4) entry.push(face); } else byEdge.set(key, [Math.min(i, j), Math.max(i, j), face]);
    }
  });
  return [...byEdge.values()]; // [i, j, face, face?]
}

function matVec(R, [x, y, z]) {
  return [R[0][0] * x + R[0][1] * y + R[0][2] * z, R[1][0] * x + R[1][1] * y + R[1][2] * z,
          R[2][0] * x + R[2][1] * y + R[2][2] * z];
}

// K as a 3×3 array from the 9 numbers of the form, or null.
export function parseK(text) {
  const numbers = (text || "").split(/[\s,;[\]]+/).filter(Boolean).map(Number);
  if (numbers.length !== 9 || numbers.some((n) => !Number.isFinite(n))) return null;
  return [numbers.slice(0, 3), numbers.slice(3, 6), numbers.slice(6, 9)];
}

// A projector for one pose: camera-space points (mm) → pixels, and which way a face is seen.
// pose: {R, t|null, frame}; K: 3×3|null; box: [x, y, w, h] in image pixels; vertices: model points (mm).
export function projector(pose, K, box, vertices) {
  const toCamera = (X) => {
    const p = matVec(pose.R, X);
    return pose.t ? [p[0] + pose.t[0], p[1] + pose.t[1], p[2] + pose.t[2]] : p;
  };
  if (pose.frame === "camera" && pose.t && K) {
    return {
      perspective: true,
      toCamera,
      toPixel: ([x, y, z]) => {
        const w = K[2][0] * x + K[2][1] * y + K[2][2] * z;
        return [(K[0][0] * x + K[0][1] * y + K[0][2] * z) / w, (K[1][0] * x + K[1][1] * y + K[1][2] * z) / w];
      },
      // a length in mm at the object's depth, in pixels (for axes drawn without a mesh)
      pixelsPerMm: K[0][0] / Math.max(pose.t[2], 1e-6),
    };
  }
  // Orthographic at the box centre. With a mesh its rotated outline is fitted to the box; without one a
  // millimetre is taken to be a pixel and the caller scales the axes to the box.
  const [bx, by, bw, bh] = box;
  let scale = 1;
  let centre = [0, 0];
  if (vertices && vertices.length) {
    let minX = Infinity; let maxX = -Infinity; let minY = Infinity; let maxY = -Infinity;
    for (const X of vertices) {
      const [x, y] = matVec(pose.R, X);
      minX = Math.min(minX, x); maxX = Math.max(maxX, x); minY = Math.min(minY, y); maxY = Math.max(maxY, y);
    }
    scale = Math.min(bw / Math.max(maxX - minX, 1e-6), bh / Math.max(maxY - minY, 1e-6));
    centre = [(minX + maxX) / 2, (minY + maxY) / 2];
  }
  const cx = bx + bw / 2;
  const cy = by + bh / 2;
  return {
    perspective: false,
    toCamera,
    toPixel: ([x, y]) => [cx + (x - centre[0]) * scale, cy + (y - centre[1]) * scale],
    pixelsPerMm: scale,
  };
}

// Draw the pose on ctx (image pixels). mesh: {vertices_mm, faces, edges, bounds_mm} or null.
// Returns what was drawn: {outline: bool, axisLengthPx}.
export function drawPose(ctx, pose, K, box, mesh) {
  const vertices = mesh ? mesh.vertices_mm : null;
  const view = projector(pose, K, box, vertices);
  const lineWidth = Math.max(1.5, ctx.canvas.width / 400);
  let outline = false;
  if (mesh && vertices.length) {
    const camera = vertices.map(view.toCamera);
    if (!view.perspective || camera.every((p) => p[2] > 1)) {
      const pixels = camera.map(view.toPixel);
      drawSilhouette(ctx, pixels, mesh.faces);
      drawOutline(ctx, camera, pixels, mesh, view.perspective, lineWidth);
      outline = true;
    }
  }
  // Axes: three quarters of the mesh's largest extent (so they reach past its surface), else half the box.
  let lengthMm;
  if (mesh) {
    const [lo, hi] = mesh.bounds_mm;
    lengthMm = 0.75 * Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
  } else {
    lengthMm = (Math.min(box[2], box[3]) / 2) / view.pixelsPerMm;
  }
  const origin = view.toCamera([0, 0, 0]);
  const originPx = view.toPixel(origin);
  const axes = [[lengthMm, 0, 0], [0, lengthMm, 0], [0, 0, lengthMm]].map((X) => view.toPixel(view.toCamera(X)));
  ctx.save();
  ctx.lineWidth = lineWidth * 1.6;
  ctx.lineCap = "round";
  axes.forEach((end, i) => {
    ctx.strokeStyle = AXIS_COLOURS[i];
    ctx.beginPath();
    ctx.moveTo(originPx[0], originPx[1]);
    ctx.lineTo(end[0], end[1]);
    ctx.stroke();
  });
  ctx.restore();
  return { outline, axisLengthPx: Math.hypot(axes[0][0] - originPx[0], axes[0][1] - originPx[1]) };
}

function drawSilhouette(ctx, pixels, faces) {
  // Every triangle filled on a layer of its own, then laid over at one opacity (overlaps do not darken).
  const layer = document.createElement("canvas");
  layer.width = ctx.canvas.width;
  layer.height = ctx.canvas.height;
  const layerCtx = layer.getContext("2d");
  layerCtx.fillStyle = FILL_COLOUR;
  layerCtx.strokeStyle = FILL_COLOUR;
  layerCtx.lineWidth = 0.5; // closes the hairline seams between filled triangles
  layerCtx.beginPath();
  for (const [a, b, c] of faces) {
    layerCtx.moveTo(pixels[a][0], pixels[a][1]);
    layerCtx.lineTo(pixels[b][0], pixels[b][1]);
    layerCtx.lineTo(pixels[c][0], pixels[c][1]);
    layerCtx.closePath();
  }
  layerCtx.fill("nonzero");
  layerCtx.stroke();
  ctx.save();
  ctx.globalAlpha = 0.3;
  ctx.drawImage(layer, 0, 0);
  ctx.restore();
}

function facesSeenFront(camera, faces, perspective) {
  return faces.map(([a, b, c]) => {
    const A = camera[a]; const B = camera[b]; const C = camera[c];
    const u = [B[0] - A[0], B[1] - A[1], B[2] - A[2]];
    const v = [C[0] - A[0], C[1] - A[1], C[2] - A[2]];
    const n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    const toFace = perspective ? A : [0, 0, 1];
    return n[0] * toFace[0] + n[1] * toFace[1] + n[2] * toFace[2] < 0;
  });
}

// The outline: edges between a face seen from the front and one seen from the back (the contour), and
// open edges of front faces.
function drawOutline(ctx, camera, pixels, mesh, perspective, lineWidth) {
  const front = facesSeenFront(camera, mesh.faces, perspective);
  ctx.save();
  ctx.strokeStyle = OUTLINE_COLOUR;
  ctx.lineWidth = lineWidth;
  ctx.lineJoin = "round";
  ctx.beginPath();
  for (const [i, j, first, second] of mesh.edges) {
    const contour = second === undefined ? front[first] : front[first] !== front[second];
    if (!contour) continue;
    ctx.moveTo(pixels[i][0], pixels[i][1]);
    ctx.lineTo(pixels[j][0], pixels[j][1]);
  }
  ctx.stroke();
  ctx.restore();
}

// The box as the form holds it: [x, y, w, h] or null.
export function parseBox(text) {
  const numbers = (text || "").split(/[\s,;[\]]+/).filter(Boolean).map(Number);
  if (numbers.length !== 4 || numbers.some((n) => !Number.isFinite(n)) || numbers[2] <= 0 || numbers[3] <= 0) return null;
  return numbers;
}

// The engine's square crop around a box: side = margin · max(w, h), centred on the box (engine/crop.py).
export function squareCrop(box, margin = 1.1) {
  const side = Math.max(1, Math.round(margin * Math.max(box[2], box[3])));
  const cx = box[0] + box[2] / 2;
  const cy = box[1] + box[3] / 2;
  return { x0: Math.round(cx - side / 2), y0: Math.round(cy - side / 2), side };
}
