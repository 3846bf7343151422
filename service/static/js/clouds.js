// Point clouds for display: parse a PLY (three.js's PLYLoader: ascii and binary, any extra
// properties), thin it to at most `maxPoints` drawable points, and colour it.

import { PLYLoader } from "three/addons/loaders/PLYLoader.js";

/** Vertex properties of the result the viewer uses (when present). */
// The properties scanclean adds to a result, by role: today's names first (output.*_name
// defaults, `scalar_` so CloudCompare reads them as scalar fields), then the older ones.
const EXTRA = {
  label: ["scalar_label", "label"],
  source_index: ["scalar_source_index", "source_index"],
  segment: ["scalar_segment", "segment"],
};

export const COLOURS = {
  kept: [0.62, 0.70, 0.78],
  removed: [1.0, 0.18, 0.33],
  invalid: [1.0, 0.8, 0.0],
};

/**
 * The vertex element of a PLY header: its declared `count` and property `names` (throws if
 * the buffer is not a PLY).
 */
function vertexElement(buffer) {
  const head = new TextDecoder("latin1").decode(
    new Uint8Array(buffer, 0, Math.min(buffer.byteLength, 1 << 16)),
  );
  const end = head.indexOf("end_header");
  if (!/^ply\r?\n/.test(head) || end < 0) {
    throw new Error("not a PLY file (no 'ply' line or no 'end_header' in the first 64 KiB)");
  }
  const names = [];
  let count = 0;
  let inVertex = false;
  for (const line of head.slice(0, end).split(/\r?\n/)) {
    const words = line.trim().split(/\s+/);
    if (words[0] === "element") {
      inVertex = words[1] === "vertex";
      if (inVertex) count = Number(words[2]);
    } else if (words[0] === "property" && inVertex) names.push(words[words.length - 1]);
  }
  return { count, names };
}

/**
 * Parse a PLY file.
 *
 * @param {ArrayBuffer} buffer
 * @returns {{count: number, declared: number, positions: Float32Array|Float64Array,
 *   label?: ArrayLike<number>, source_index?: ArrayLike<number>, segment?: ArrayLike<number>}}
 *   positions are (count*3); `declared` is the header's vertex count (PLYLoader stops
 *   quietly at a truncated or unreadable body, so `count` can be smaller).
 */
export function parsePly(buffer) {
  const { count: declared, names: present } = vertexElement(buffer);
  const loader = new PLYLoader();
  // Map only the properties the file has: PLYLoader fills absent ones with undefined.
  const mapping = {};
  for (const [role, names] of Object.entries(EXTRA)) {
    const name = names.find((n) => present.includes(n));
    if (name) mapping[role] = [name];
  }
  loader.setCustomPropertyNameMapping(mapping);
  const geometry = loader.parse(buffer);
  const positions = geometry.attributes.position.array;
  const cloud = { count: positions.length / 3, declared, positions };
  for (const role of Object.keys(mapping)) cloud[role] = geometry.attributes[role].array;
  return cloud;
}

/** Centre of the bounding box of the finite points (float64), or [0, 0, 0]. */
export function centreOf(positions) {
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < positions.length; i += 3) {
    for (let a = 0; a < 3; a++) {
      const v = positions[i + a];
      if (v < lo[a]) lo[a] = v;
      if (v > hi[a]) hi[a] = v;
    }
  }
  return lo.map((l, a) => (Number.isFinite(l) ? (l + hi[a]) / 2 : 0));
}

/**
 * The points to draw: every `stride`-th point (stride = ceil(count / maxPoints)) that has
 * finite coordinates, shifted by `-origin` (so float32 keeps the precision of scans far from
 * their origin, e.g. georeferenced ones).
 *
 * @returns {{positions: Float32Array, index: Uint32Array, total: number, stride: number}}
 *   `index[j]` is the cloud's own index of drawn point j.
 */
export function thin(cloud, maxPoints, origin) {
  const stride = Math.max(1, Math.ceil(cloud.count / maxPoints));
  const src = cloud.positions;
  const index = new Uint32Array(Math.ceil(cloud.count / stride));
  let m = 0;
  for (let i = 0; i < cloud.count; i += stride) {
    if (Number.isFinite(src[3 * i]) && Number.isFinite(src[3 * i + 1]) && Number.isFinite(src[3 * i + 2])) {
      index[m++] = i;
    }
  }
  const positions = new Float32Array(3 * m);
  for (let j = 0; j < m; j++) {
    for (let a = 0; a < 3; a++) positions[3 * j + a] = src[3 * index[j] + a] - origin[a];
  }
  return { positions, index: index.subarray(0, m), total: cloud.count, stride };
}

/**
 * Per-point attributes of the input and of the result, each indexed by its own cloud's
 * points: `label`, `segment` and `displacement` (|cleaned - input|, in the cloud's units).
 * The result's `source_index` links the two; the labels come from GET /v1/jobs/{id}/labels.
 */
export function jobAttributes(input, result, labels) {
  const res = { label: result.label, segment: result.segment, displacement: null };
  const inp = { label: labels, segment: null, displacement: null };
  const src = result.source_index;
  if (!src || !input) return { input: inp, result: res };
  res.displacement = new Float32Array(result.count);
  inp.displacement = new Float32Array(input.count).fill(Number.NaN);
  if (result.segment) inp.segment = new Int32Array(input.count).fill(-1);
  for (let j = 0; j < result.count; j++) {
    const i = src[j];
    let d2 = 0;
    for (let a = 0; a < 3; a++) {
      const d = result.positions[3 * j + a] - input.positions[3 * i + a];
      d2 += d * d;
    }
    res.displacement[j] = Math.sqrt(d2);
    if (!result.label || result.label[j] === 0) {
      inp.displacement[i] = res.displacement[j];
      if (inp.segment) inp.segment[i] = result.segment[j];
    }
  }
  return { input: inp, result: res };
}

/** The value below which 99 % of the finite displacements lie (the colour scale's top). */
export function displacementScale(...arrays) {
  const values = [];
  for (const array of arrays) {
    if (!array) continue;
    const step = Math.max(1, Math.floor(array.length / 20000));
    for (let i = 0; i < array.length; i += step) if (Number.isFinite(array[i])) values.push(array[i]);
  }
  if (!values.length) return 0;
  values.sort((a, b) => a - b);
  return values[Math.floor(0.99 * (values.length - 1))];
}

function segmentColour(segment) {
  // Golden-ratio hues (neighbouring ids far apart), kept out of the reds of removed points.
  const h = 0.1 + 0.75 * ((0.5 + segment * 0.618033988749895) % 1);
  const s = 0.7;
  const l = 0.55;
  const f = (n) => {
    const k = (n + h * 12) % 12;
    return l - s * Math.min(l, 1 - l) * Math.max(-1, Math.min(k - 3, 9 - k, 1));
  };
  return [f(0), f(8), f(4)];
}

const RAMP = [
  [0.27, 0.0, 0.33],
  [0.13, 0.57, 0.55],
  [0.99, 0.91, 0.15],
];

function rampColour(t) {
  const x = Math.min(Math.max(t, 0), 1) * (RAMP.length - 1);
  const i = Math.min(Math.floor(x), RAMP.length - 2);
  const f = x - i;
  return RAMP[i].map((c, a) => c + f * (RAMP[i + 1][a] - c));
}

/**
 * RGB (0..1) per drawn point of `view` (from {@link thin}) for a colouring `mode`
 * ('label' | 'segment' | 'displacement'). Removed points are always in COLOURS.removed.
 */
export function colour(view, attrs, mode, scale) {
  const out = new Float32Array(3 * view.index.length);
  for (let j = 0; j < view.index.length; j++) {
    const i = view.index[j];
    const label = attrs?.label ? attrs.label[i] : 0;
    let rgb = label === 1 ? COLOURS.removed : label === 2 ? COLOURS.invalid : COLOURS.kept;
    if (label === 0 && mode === "segment" && attrs?.segment && attrs.segment[i] >= 0) {
      rgb = segmentColour(attrs.segment[i]);
    } else if (label === 0 && mode === "displacement" && attrs?.displacement && scale > 0) {
      const d = attrs.displacement[i];
      if (Number.isFinite(d)) rgb = rampColour(d / scale);
    }
    out[3 * j] = rgb[0];
    out[3 * j + 1] = rgb[1];
    out[3 * j + 2] = rgb[2];
  }
  return out;
}

/** One flag per drawn point of `view`: 1 where the point was removed (label != 0). */
export function removedMask(view, attrs) {
  const mask = new Uint8Array(view.index.length);
  if (attrs?.label) for (let j = 0; j < mask.length; j++) mask[j] = attrs.label[view.index[j]] !== 0;
  return mask;
}

/** CSS colour of an RGB triple, for the legend. */
export function css(rgb) {
  return `rgb(${rgb.map((c) => Math.round(c * 255)).join(",")})`;
}

export const rampCss = (t) => css(rampColour(t));
