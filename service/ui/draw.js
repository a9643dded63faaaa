// Drawing a pose over the image: the object's projected silhouette and its outline (from the service's
// coarse mesh, GET /objects/{id}/coarse-mesh) and its axes. Frames as docs/conventions.md states them:
//   * frame "camera" (K given): X_cam = R·X + t, pixels = K·X_cam / z (perspective, the image's own camera);
//   * frame "crop" (no K): R is the pose seen by a virtual camera looking through the box centre, with no
//     depth, so the object is drawn orthographically at the box centre, scaled so its outline fits the box.

const AXIS_COLOURS = ["#e53935", "#43a047", "#1e88e5"]; // x, y, z: red, green, blue
const OUTLINE_COLOUR = "#ffeb3b";
const FILL_COLOUR = "#00e5ff";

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

// Draw the pose on ctx (image pixels). mesh: {vertices_mm, faces, bounds_mm} (the coarse mesh) or null.
// Returns what was drawn: {outline: bool, axisLengthPx}.
export function drawPose(ctx, pose, K, box, mesh) {
  const vertices = mesh ? mesh.vertices_mm : null;
  const view = projector(pose, K, box, vertices);
  const lineWidth = Math.max(1.5, ctx.canvas.width / 400);
  let outline = false;
  if (mesh && vertices.length) {
    const camera = vertices.map(view.toCamera);
    if (!view.perspective || camera.every((p) => p[2] > 1)) {
      drawSilhouette(ctx, camera.map(view.toPixel), mesh.faces, lineWidth);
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

// The projected mesh: every triangle filled into a mask, the mask's pinholes (where the coarse mesh's
// clustering dropped a face) closed, then laid over the image translucent, with its boundary — the outer
// edge and the holes of real size — opaque: the outline.
function drawSilhouette(ctx, pixels, faces, lineWidth) {
  const thickness = Math.max(1, Math.round(lineWidth));
  // Work on the projection's bounding rectangle only (with a margin of outside around it).
  const pad = thickness + 2;
  const xs = pixels.map((q) => q[0]);
  const ys = pixels.map((q) => q[1]);
  const left = Math.max(0, Math.floor(Math.min(...xs)) - pad);
  const top = Math.max(0, Math.floor(Math.min(...ys)) - pad);
  const width = Math.min(ctx.canvas.width, Math.ceil(Math.max(...xs)) + pad) - left;
  const height = Math.min(ctx.canvas.height, Math.ceil(Math.max(...ys)) + pad) - top;
  if (width <= 0 || height <= 0) return;
  const layer = document.createElement("canvas");
  layer.width = width;
  layer.height = height;
  const layerCtx = layer.getContext("2d", { willReadFrequently: true });
  layerCtx.fillStyle = "#000";
  // One path per triangle: in one path, front- and back-facing triangles wind oppositely and cancel out.
  for (const [a, b, c] of faces) {
    layerCtx.beginPath();
    layerCtx.moveTo(pixels[a][0] - left, pixels[a][1] - top);
    layerCtx.lineTo(pixels[b][0] - left, pixels[b][1] - top);
    layerCtx.lineTo(pixels[c][0] - left, pixels[c][1] - top);
    layerCtx.fill();
  }
  const { data } = layerCtx.getImageData(0, 0, width, height);
  const mask = new Uint8Array(width * height);
  for (let i = 0; i < mask.length; i++) mask[i] = data[i * 4 + 3] > 127 ? 1 : 0;
  const outside = outsideOf(mask, width, height);
  const seesOutside = (x, y) => x < 0 || y < 0 || x >= width || y >= height || outside[y * width + x] === 1;
  const fill = hexColour(FILL_COLOUR);
  const line = hexColour(OUTLINE_COLOUR);
  const overlay = new ImageData(width, height);
  for (let y = 0; y < height; y++) {
    for (let x = 0; x < width; x++) {
      if (outside[y * width + x]) continue;
      let edge = false;
      for (let d = 1; d <= thickness && !edge; d++) {
        edge = seesOutside(x - d, y) || seesOutside(x + d, y) || seesOutside(x, y - d) || seesOutside(x, y + d);
      }
      const i = (y * width + x) * 4;
      const [r, g, b] = edge ? line : fill;
      overlay.data[i] = r; overlay.data[i + 1] = g; overlay.data[i + 2] = b; overlay.data[i + 3] = edge ? 255 : 77;
    }
  }
  layerCtx.clearRect(0, 0, width, height);
  layerCtx.putImageData(overlay, 0, 0);
  ctx.drawImage(layer, left, top);
}

const hexColour = (hex) => [1, 3, 5].map((i) => parseInt(hex.slice(i, i + 2), 16));

// 1 where a pixel is outside the silhouette: unmasked and reached from the border, or in a hole of the mask
// at least MIN_HOLE_FRACTION of the silhouette's area (a smaller hole is a pinhole and counts as inside).
const MIN_HOLE_FRACTION = 0.01;
function outsideOf(mask, width, height) {
  const state = new Uint8Array(mask.length); // 0 unvisited, 1 outside, 2 pinhole
  const stack = new Int32Array(mask.length);
  const region = [];
  const flood = (start) => { // the unmasked, unvisited region around start, as pixel indices
    region.length = 0;
    let top = 0;
    stack[top++] = start;
    state[start] = 3;
    while (top) {
      const i = stack[--top];
      region.push(i);
      const x = i % width;
      for (const j of [x > 0 ? i - 1 : -1, x < width - 1 ? i + 1 : -1, i - width, i + width]) {
        if (j >= 0 && j < mask.length && !mask[j] && !state[j]) { state[j] = 3; stack[top++] = j; }
      }
    }
    return region;
  };
  for (let x = 0; x < width; x++) {
    for (const i of [x, (height - 1) * width + x]) if (!mask[i] && !state[i]) for (const j of flood(i)) state[j] = 1;
  }
  for (let y = 0; y < height; y++) {
    for (const i of [y * width, y * width + width - 1]) if (!mask[i] && !state[i]) for (const j of flood(i)) state[j] = 1;
  }
  let area = 0;
  for (let i = 0; i < mask.length; i++) area += mask[i];
  const minHole = Math.max(16, MIN_HOLE_FRACTION * area);
  for (let i = 0; i < mask.length; i++) {
    if (mask[i] || state[i]) continue;
    const hole = flood(i);
    const mark = hole.length >= minHole ? 1 : 2;
    for (const j of hole) state[j] = mark;
  }
  for (let i = 0; i < state.length; i++) state[i] = state[i] === 1 ? 1 : 0;
  return state;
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
