// node --test: the viewer's camera math against the pinhole projection the service's renderer
// uses (u = fx·X/Z + cx in the OpenCV camera frame), through three.js's own matrices.
import { test } from "node:test";
import assert from "node:assert/strict";
import * as THREE from "three";
import { cameraFromPose, frustumSegments, plyVertexCount, projectionFromIntrinsics, rotate } from "../src/camera.js";

const k = { fx: 80, fy: 82, cx: 33.5, cy: 22.25, width: 64, height: 48 };
// A camera-to-world pose: turned and moved off the origin.
const axis = new THREE.Vector3(0.3, -0.8, 0.5).normalize();
const q = new THREE.Quaternion().setFromAxisAngle(axis, 0.7);
const pose = { position: [0.4, -0.2, 1.1], quaternion_xyzw: [q.x, q.y, q.z, q.w] };

/** The service's projection of world point `p`: T_cw = T_wc⁻¹, then the pinhole. */
function servicePixel(p) {
  const t = new THREE.Vector3(...p).sub(new THREE.Vector3(...pose.position));
  const c = t.applyQuaternion(q.clone().invert());
  return [(k.fx * c.x) / c.z + k.cx, (k.fy * c.y) / c.z + k.cy];
}

/** A three.js camera placed at `pose` as the viewer places it. */
function placedCamera() {
  const cam = new THREE.PerspectiveCamera();
  const placed = cameraFromPose(pose);
  cam.position.fromArray(placed.position);
  cam.quaternion.fromArray(placed.quaternion);
  cam.updateMatrixWorld(true);
  return cam;
}

test("a world point lands on the pixel the service renders it at", () => {
  const cam = placedCamera();
  cam.projectionMatrix.set(...projectionFromIntrinsics(k, 0.01, 100));
  cam.projectionMatrixInverse.copy(cam.projectionMatrix).invert();
  for (const c of [[0, 0, 2], [0.5, -0.3, 1.5], [-0.7, 0.4, 3]]) {
    // A point in front of the camera, placed in the service's camera frame.
    const d = rotate(pose.quaternion_xyzw, c);
    const p = [d[0] + pose.position[0], d[1] + pose.position[1], d[2] + pose.position[2]];
    const [u, v] = servicePixel(p);
    const ndc = new THREE.Vector3(...p).project(cam);
    assert.ok(Math.abs((ndc.x + 1) * 0.5 * k.width - u) < 1e-6, `u ${ndc.x} vs ${u}`);
    assert.ok(Math.abs((1 - ndc.y) * 0.5 * k.height - v) < 1e-6, `v ${ndc.y} vs ${v}`);
    assert.ok(ndc.z > -1 && ndc.z < 1, "inside the depth range");
  }
});

test("a point behind the service camera is behind the three.js camera", () => {
  const cam = placedCamera();
  const d = rotate(pose.quaternion_xyzw, [0, 0, -1]);
  const p = new THREE.Vector3(d[0], d[1], d[2]).add(new THREE.Vector3(...pose.position));
  assert.ok(p.applyMatrix4(cam.matrixWorldInverse).z > 0);
});

test("rotate agrees with three.js", () => {
  const v = new THREE.Vector3(0.2, -1.3, 0.7).applyQuaternion(q);
  const r = rotate(pose.quaternion_xyzw, [0.2, -1.3, 0.7]);
  assert.ok(Math.hypot(r[0] - v.x, r[1] - v.y, r[2] - v.z) < 1e-12);
});

test("frustum corners project to the image corners", () => {
  const s = frustumSegments(pose, k, 0.5);
  assert.equal(s.length, 8 * 2 * 3);
  const corner = s.slice(3, 6);
  const [u, v] = servicePixel(corner);
  assert.ok(Math.abs(u) < 1e-6 && Math.abs(v) < 1e-6, `${u} ${v}`);
});

test("the PLY header's vertex count is read, anything else is null", () => {
  const enc = new TextEncoder();
  const ply = enc.encode("ply\nformat binary_little_endian 1.0\nelement vertex 1234\nproperty float x\nend_header\n");
  assert.equal(plyVertexCount(ply), 1234);
  assert.equal(plyVertexCount(enc.encode("{\"not\": \"a ply\"}")), null);
});
