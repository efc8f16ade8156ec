// Between the service's cameras and three.js's. The service's poses are camera-to-world in
// the OpenCV convention (x right, y down, z forward; pixel centres at +0.5, as its renderer
// and `/render` use); a three.js camera looks down −z with y up. These are plain arrays so
// that node's test runner checks them without a browser.

/**
 * three.js's camera placement for a service pose `{position, quaternion_xyzw}`: the same
 * centre, the rotation turned by π about the camera's x axis (y down → up, z forward →
 * backward). Returns `{position: [x, y, z], quaternion: [x, y, z, w]}`.
 */
export function cameraFromPose(pose) {
  const [x, y, z, w] = pose.quaternion_xyzw;
  // q ⊗ (1, 0, 0, 0)_xyzw, the half-turn about x, multiplied out.
  return { position: [...pose.position], quaternion: [w, z, -y, -x] };
}

/**
 * The OpenGL projection (row-major, as `THREE.Matrix4.set` takes it) of a pinhole camera
 * `{fx, fy, cx, cy, width, height}` in pixels: a point the service projects to pixel (u, v)
 * lands at NDC (2u/W − 1, 1 − 2v/H), whatever size the canvas has at the camera's aspect.
 */
export function projectionFromIntrinsics(k, near, far) {
  const { fx, fy, cx, cy, width: w, height: h } = k;
  return [
    (2 * fx) / w, 0, 1 - (2 * cx) / w, 0,
    0, (2 * fy) / h, (2 * cy) / h - 1, 0,
    0, 0, -(far + near) / (far - near), (-2 * far * near) / (far - near),
    0, 0, -1, 0,
  ];
}

/** `v` (3) rotated by the unit quaternion `q` (xyzw). */
export function rotate(q, v) {
  const [x, y, z, w] = q;
  // t = 2 q_v × v; v' = v + w t + q_v × t
  const tx = 2 * (y * v[2] - z * v[1]);
  const ty = 2 * (z * v[0] - x * v[2]);
  const tz = 2 * (x * v[1] - y * v[0]);
  return [
    v[0] + w * tx + (y * tz - z * ty),
    v[1] + w * ty + (z * tx - x * tz),
    v[2] + w * tz + (x * ty - y * tx),
  ];
}

/**
 * A camera's frustum drawn to depth `d` in world units: 8 segments (16 points, flat xyz) from
 * the centre to the image corners and around the image rectangle.
 */
export function frustumSegments(pose, k, d) {
  const c = pose.position;
  const corner = (u, v) => {
    const p = rotate(pose.quaternion_xyzw, [((u - k.cx) / k.fx) * d, ((v - k.cy) / k.fy) * d, d]);
    return [p[0] + c[0], p[1] + c[1], p[2] + c[2]];
  };
  const q = [corner(0, 0), corner(k.width, 0), corner(k.width, k.height), corner(0, k.height)];
  const out = [];
  for (let i = 0; i < 4; i++) out.push(...c, ...q[i], ...q[i], ...q[(i + 1) % 4]);
  return out;
}

/** The number of vertices a binary 3DGS PLY declares (`element vertex N`), or null. */
export function plyVertexCount(bytes) {
  const head = new TextDecoder().decode(bytes.subarray(0, Math.min(bytes.length, 4096)));
  const end = head.indexOf("end_header");
  if (!head.startsWith("ply") || end < 0) return null;
  const m = /element vertex (\d+)/.exec(head.slice(0, end));
  return m ? Number(m[1]) : null;
}
