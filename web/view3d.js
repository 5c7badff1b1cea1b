// The room in 3D as the daemon sees it: the arms as the planner's capsules and tools at their live
// joint angles, targets as ghost poses, tracked bodies, registered obstacles (box and safety
// sphere), the hand and its trigger distance, each arm's closest pair, the coil, the field at the
// catheter tip and its predicted bend, the tracker's cameras, the workspace hemisphere and the
// floor. Units: mm, in {G} (z up).
//
// Drawn on demand (a telemetry frame, a camera move), not in a render loop: a console left open
// costs the clinician's machine (and the daemon's, in the tests) nothing between frames.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { TransformControls } from "three/addons/controls/TransformControls.js";
import { CSS2DObject, CSS2DRenderer } from "three/addons/renderers/CSS2DRenderer.js";

const ARM_COLOURS = { ur10: 0xff9f43, ur5: 0x54a0ff };
const BACKGROUND = 0x0b0e11;
const Y = new THREE.Vector3(0, 1, 0);

function label(text, className = "label3d") {
  const el = document.createElement("div");
  el.className = className;
  el.textContent = text;
  return new CSS2DObject(el);
}

function setLabel(object, text) {
  if (object.element.textContent !== text) object.element.textContent = text;
}

function rotvecQuaternion(r) {
  const angle = Math.hypot(r[0], r[1], r[2]);
  const q = new THREE.Quaternion();
  if (angle > 1e-12) q.setFromAxisAngle(new THREE.Vector3(r[0] / angle, r[1] / angle, r[2] / angle), angle);
  return q;
}

function matrixQuaternion(R) {  // 3×3 row-major rotation → quaternion
  const m = new THREE.Matrix4().set(R[0][0], R[0][1], R[0][2], 0, R[1][0], R[1][1], R[1][2], 0,
                                    R[2][0], R[2][1], R[2][2], 0, 0, 0, 0, 1);
  return new THREE.Quaternion().setFromRotationMatrix(m);
}

function place(mesh, a, b) {  // a mesh built along +y, from point a to point b
  const va = new THREE.Vector3(...a), vb = new THREE.Vector3(...b);
  mesh.position.copy(va).add(vb).multiplyScalar(0.5);
  const dir = vb.sub(va);
  if (dir.lengthSq() > 1e-9) mesh.quaternion.setFromUnitVectors(Y, dir.normalize());
}

function disposeTree(object) {
  object.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) (Array.isArray(o.material) ? o.material : [o.material]).forEach((m) => m.dispose());
    if (o.element && o.element.parentNode) o.element.parentNode.removeChild(o.element);
  });
}

// Which WebGL this machine has: a software renderer (no GPU: SwiftShader, llvmpipe) draws every
// pixel on the CPU the daemon may share, so the view draws lighter there (no antialiasing, one
// pixel per CSS pixel, at most SOFTWARE_FPS frames a second).
const SOFTWARE_FPS = 15;
const FRUSTUM_MM = 600;
export function rendererInfo() {
  const probe = document.createElement("canvas").getContext("webgl2");
  if (!probe) return { name: "none", software: true };
  const debug = probe.getExtension("WEBGL_debug_renderer_info");
  const name = debug ? probe.getParameter(debug.UNMASKED_RENDERER_WEBGL) : "unknown";
  const lose = probe.getExtension("WEBGL_lose_context");
  if (lose) lose.loseContext();
  return { name, software: /swiftshader|llvmpipe|softpipe|software/i.test(name) };
}

export class RoomView {
  constructor(container) {
    this.container = container;
    this.gpu = rendererInfo();
    this.renderer = new THREE.WebGLRenderer({ antialias: !this.gpu.software, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(this.gpu.software ? 1 : Math.min(window.devicePixelRatio || 1, 2));
    // ?fps=max: no cap on a software renderer (bench/console.py measures what it could draw)
    const uncapped = new URLSearchParams(location.search).get("fps") === "max";
    this.minInterval = this.gpu.software && !uncapped ? 1000 / SOFTWARE_FPS : 0;
    this.lastRender = 0;
    this.renderer.setClearColor(BACKGROUND);
    container.appendChild(this.renderer.domElement);
    this.labels = new CSS2DRenderer();
    this.labels.domElement.className = "labels3d";
    container.appendChild(this.labels.domElement);

    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(45, 1, 10, 30000);
    this.camera.up.set(0, 0, 1);
    this.controls = new OrbitControls(this.camera, this.labels.domElement);
    this.controls.addEventListener("change", () => this.requestRender());
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x223344, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.4);
    sun.position.set(1500, -2000, 3000);
    this.scene.add(sun);
    this.scene.add(new THREE.AxesHelper(150));

    this.arms = new Map();
    this.bodies = new Map();
    this.objects = new Map();
    this.workspace = null;
    this.room = null;
    this.catheter = null;
    this.frames = 0;
    this.renders = 0;
    this.renderTimes = [];
    this._pending = false;
    this.setWorkspace({ center_mm: [0, 0, 0], radius_mm: 1300, floor_z_mm: 0 });
    this.preset("front");
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  // ---- the room's frame: floor, workspace, presets --------------------------------------------

  setWorkspace(ws) {
    const key = JSON.stringify(ws);
    if (this.workspace && this.workspace.key === key) return;
    if (this.room) { this.scene.remove(this.room); disposeTree(this.room); }
    const r = ws.radius_mm, c = ws.center_mm, floor = ws.floor_z_mm ?? 0;
    this.workspace = { ...ws, key };
    const room = new THREE.Group();
    const size = 2 * Math.ceil((r + 300) / 100) * 100;
    const grid = new THREE.GridHelper(size, size / 100, 0x3a4452, 0x222a33);
    grid.rotation.x = Math.PI / 2;  // into the xy plane
    grid.position.set(c[0], c[1], floor);
    room.add(grid);
    const dome = new THREE.Mesh(
      new THREE.SphereGeometry(r, 48, 16, 0, 2 * Math.PI, 0, Math.PI / 2),
      new THREE.MeshBasicMaterial({ color: 0x4b6584, wireframe: true, transparent: true, opacity: 0.12 }));
    dome.rotation.x = Math.PI / 2;  // its pole up the z axis
    dome.position.set(c[0], c[1], c[2]);
    room.add(dome);
    const legend = label(`workspace r ${r.toFixed(0)} mm`, "label3d dim");
    legend.position.set(c[0] + r, c[1], Math.max(c[2], floor));
    room.add(legend);
    this.room = room;
    this.scene.add(room);
    this.requestRender();
  }

  // The tracker's cameras: each a pyramid of its field of view, cut at FRUSTUM_MM (its full
  // range, metres away, would hide the room), its apex at the lens.
  setCameras(cameras) {
    const key = JSON.stringify(cameras);
    if (this.cameras && this.cameras.key === key) return;
    if (this.cameras) { this.scene.remove(this.cameras.group); disposeTree(this.cameras.group); }
    const group = new THREE.Group();
    const depth = FRUSTUM_MM;
    for (const c of cameras) {
      const at = new THREE.Vector3(...c.position_mm);
      const [x, y, z] = c.axes.map((row) => new THREE.Vector3(...row));
      const sx = Math.tan((c.fov_h_deg * Math.PI) / 360), sy = Math.tan((c.fov_v_deg * Math.PI) / 360);
      const corners = [[-1, -1], [1, -1], [1, 1], [-1, 1]].map(([i, j]) => at.clone()
        .addScaledVector(z, depth).addScaledVector(x, i * sx * depth).addScaledVector(y, j * sy * depth));
      const points = [];
      corners.forEach((corner, k) => points.push(at, corner, corner, corners[(k + 1) % 4]));
      const lines = new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(points),
                                           new THREE.LineBasicMaterial({ color: 0x8395a7, transparent: true, opacity: 0.6 }));
      const text = label(`camera ${c.name}`, "label3d dim");
      text.position.copy(at).add(new THREE.Vector3(0, 0, 60));
      group.add(lines, text);
    }
    this.scene.add(group);
    this.cameras = { group, key, count: cameras.length };
    this.requestRender();
  }

  preset(name) {
    const c = this.workspace.center_mm, r = this.workspace.radius_mm;
    const look = new THREE.Vector3(c[0], c[1], c[2] + 300);
    const at = {
      top: [c[0], c[1] - 1, c[2] + 3.2 * r],
      front: [c[0] + 0.2 * r, c[1] - 2.2 * r, c[2] + 1.3 * r],
    };
    const arm = this.arms.get(name);
    if (arm && arm.base) {
      const b = arm.base;
      const side = b[0] < c[0] ? -1 : 1;
      at[name] = [b[0] + side * 1.2 * r, b[1] - 0.9 * r, b[2] + 0.9 * r];
      look.set(b[0], b[1], b[2] + 400);
    }
    const p = at[name] || at.front;
    this.camera.position.set(...p);
    this.controls.target.copy(look);
    this.controls.update();
    this.requestRender();
  }

  resize() {
    const w = Math.max(this.container.clientWidth, 100), h = Math.max(this.container.clientHeight, 100);
    this.renderer.setSize(w, h, false);
    this.labels.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  requestRender() {
    if (this._pending) return;
    this._pending = true;
    const wait = this.lastRender + this.minInterval - performance.now();
    const draw = () => requestAnimationFrame(() => { this._pending = false; this.render(); });
    if (wait > 0) setTimeout(draw, wait); else draw();
  }

  render() {
    const started = performance.now();
    this.lastRender = started;
    this.renderer.render(this.scene, this.camera);
    this.labels.render(this.scene, this.camera);
    this.renders += 1;
    this.renderTimes.push(performance.now() - started);
    if (this.renderTimes.length > 120) this.renderTimes.shift();
  }

  // ---- a telemetry frame ----------------------------------------------------------------------

  update(frame) {
    if (frame.workspace) this.setWorkspace(frame.workspace);
    if (frame.cameras) this.setCameras(frame.cameras);
    for (const arm of frame.arms || []) this.updateArm(arm);
    if (frame.world) { this.updateBodies(frame.world.bodies || []); this.updateObjects(frame.world.objects || [], frame.arms || []); }
    this.updateCatheter(frame.catheter);
    this.frames += 1;
    this.requestRender();
  }

  armView(arm) {
    let view = this.arms.get(arm.name);
    if (view) return view;
    const colour = ARM_COLOURS[arm.name] ?? 0xc8d6e5;
    const group = new THREE.Group();
    const material = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.55, metalness: 0.1,
                                                      transparent: true, opacity: 0.9 });
    const tcp = new THREE.AxesHelper(90);
    const ghost = new THREE.Group();
    ghost.add(new THREE.Mesh(new THREE.SphereGeometry(18, 16, 12),
                             new THREE.MeshBasicMaterial({ color: colour, transparent: true, opacity: 0.35 })));
    const ghostAxes = new THREE.AxesHelper(110);
    ghostAxes.material.transparent = true;
    ghostAxes.material.opacity = 0.5;
    ghost.add(ghostAxes);
    const ghostLabel = label("", "label3d dim");
    ghost.add(ghostLabel);
    const pairLine = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3()]),
                                    new THREE.LineBasicMaterial({ color: 0xff6b6b }));
    const pairLabel = label("", "label3d warn");
    pairLine.add(pairLabel);
    const name = label(arm.name, "label3d strong");
    group.add(tcp, ghost, pairLine, name);
    this.scene.add(group);
    view = { group, material, colour, tcp, ghost, ghostLabel, pairLine, pairLabel, name, parts: [], partsKey: null,
             chain: null, base: null, state: null };
    this.arms.set(arm.name, view);
    return view;
  }

  buildParts(view, parts) {
    for (const mesh of view.parts) { view.group.remove(mesh); mesh.geometry.dispose(); }
    view.parts = parts.map((p) => {
      let geometry;
      if (p.kind === "capsule") {
        const length = Math.hypot(p.b_mm[0] - p.a_mm[0], p.b_mm[1] - p.a_mm[1], p.b_mm[2] - p.a_mm[2]);
        geometry = new THREE.CapsuleGeometry(p.radius_mm, length, 4, 16);
      } else if (p.kind === "cylinder") {
        geometry = new THREE.CylinderGeometry(p.size_mm[0], p.size_mm[0], p.size_mm[1], 24);
        geometry.rotateX(Math.PI / 2);  // its axis along the part's z
      } else {
        geometry = new THREE.BoxGeometry(...p.size_mm);
      }
      const mesh = new THREE.Mesh(geometry, view.material);
      mesh.userData = { name: p.name, kind: p.kind };
      view.group.add(mesh);
      return mesh;
    });
  }

  updateArm(arm) {
    const view = this.armView(arm);
    view.base = arm.base_mm || view.base;
    view.state = arm.state;
    const parts = arm.parts || [];
    const key = parts.map((p) => `${p.name}:${p.kind}:${p.radius_mm ?? p.size_mm}`).join("|");
    if (key !== view.partsKey) { this.buildParts(view, parts); view.partsKey = key; }
    parts.forEach((p, i) => {
      const mesh = view.parts[i];
      if (p.kind === "capsule") place(mesh, p.a_mm, p.b_mm);
      else { mesh.position.set(...p.center_mm); mesh.quaternion.copy(matrixQuaternion(p.rotation)); }
    });
    if (!parts.length && arm.links_mm) this.drawChain(view, arm.links_mm);
    // a fault, an estop or a lost link shows on the arm itself, and in its label's words
    const alarm = ["fault", "estop", "emergency_standby"].includes(arm.state) || (arm.link && arm.link.state !== "connected");
    view.material.emissive.setHex(alarm ? 0x661111 : 0x000000);
    setLabel(view.name, `${arm.name}: ${arm.state}${arm.reason ? ` (${arm.reason})` : ""}`);
    if (arm.tcp) {
      view.tcp.position.set(...arm.tcp.position_mm);
      view.tcp.quaternion.copy(rotvecQuaternion(arm.tcp.rotvec_rad));
      view.name.position.set(arm.tcp.position_mm[0], arm.tcp.position_mm[1], arm.tcp.position_mm[2] + 160);
    }
    view.ghost.visible = Boolean(arm.target);
    if (arm.target) {
      view.ghost.position.set(...arm.target.position_mm);
      view.ghost.quaternion.copy(rotvecQuaternion(arm.target.rotvec_rad));
      setLabel(view.ghostLabel, `${arm.name} target`);
    }
    const pair = arm.closest_pair;
    view.pairLine.visible = Boolean(pair);
    if (pair) {
      const positions = view.pairLine.geometry.attributes.position;
      positions.setXYZ(0, ...pair.p_r_mm);
      positions.setXYZ(1, ...pair.p_n_mm);
      positions.needsUpdate = true;
      view.pairLine.geometry.computeBoundingSphere();
      view.pairLabel.position.set((pair.p_r_mm[0] + pair.p_n_mm[0]) / 2, (pair.p_r_mm[1] + pair.p_n_mm[1]) / 2,
                                  (pair.p_r_mm[2] + pair.p_n_mm[2]) / 2);
      setLabel(view.pairLabel, `${pair.distance_mm.toFixed(0)} mm ${pair.part}↔${pair.other}`);
    }
  }

  drawChain(view, points) {  // no planner geometry (a mock arm): the joint chain as a line
    if (!view.chain) {
      view.chain = new THREE.Line(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: view.colour }));
      view.group.add(view.chain);
    }
    view.chain.geometry.setFromPoints(points.map((p) => new THREE.Vector3(...p)));
  }

  updateBodies(bodies) {
    const seen = new Set();
    for (const body of bodies) {
      seen.add(body.name);
      let view = this.bodies.get(body.name);
      if (!view) {
        const group = new THREE.Group();
        const axes = new THREE.AxesHelper(60);
        axes.material.transparent = true;
        const dot = new THREE.Mesh(new THREE.SphereGeometry(8, 12, 8),
                                   new THREE.MeshBasicMaterial({ color: 0xc8d6e5, transparent: true }));
        const text = label(body.name, "label3d");
        text.position.set(0, 0, 40);
        group.add(axes, dot, text);
        this.scene.add(group);
        view = { group, axes, dot, text };
        this.bodies.set(body.name, view);
      }
      view.group.position.set(...body.position_mm);
      view.group.quaternion.copy(rotvecQuaternion(body.rotvec_rad));
      // not by colour alone: the label says it, the body fades
      const look = body.lost ? "lost" : body.valid ? "visible" : "not seen";
      const opacity = body.lost ? 0.15 : body.valid ? 1.0 : 0.4;
      view.axes.material.opacity = opacity;
      view.dot.material.opacity = opacity;
      view.dot.material.color.setHex(body.lost ? 0x777777 : 0xc8d6e5);
      setLabel(view.text, look === "visible" ? body.name : `${body.name} (${look})`);
      view.look = look;
    }
    for (const [name, view] of this.bodies) {
      if (!seen.has(name)) { this.scene.remove(view.group); disposeTree(view.group); this.bodies.delete(name); }
    }
  }

  updateObjects(objects, arms) {
    const seen = new Set();
    const trigger = Math.max(0, ...arms.map((a) => (a.hand && a.hand.trigger_mm) || 0));
    for (const o of objects) {
      seen.add(o.label);
      let view = this.objects.get(o.label);
      if (!view) {
        const group = new THREE.Group();
        const colour = o.is_hand ? 0xff6b6b : 0xfeca57;
        const edges = new THREE.LineSegments(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: colour }));
        const sphere = new THREE.Mesh(new THREE.SphereGeometry(1, 24, 16),
                                      new THREE.MeshBasicMaterial({ color: colour, wireframe: true, transparent: true,
                                                                    opacity: 0.25 }));
        const triggerZone = new THREE.Mesh(new THREE.SphereGeometry(1, 24, 16),
                                           new THREE.MeshBasicMaterial({ color: 0xff6b6b, transparent: true,
                                                                         opacity: 0.08, depthWrite: false }));
        triggerZone.visible = o.is_hand;
        const text = label(o.label, o.is_hand ? "label3d warn" : "label3d");
        group.add(edges, sphere, triggerZone, text);
        this.scene.add(group);
        view = { group, edges, sphere, triggerZone, text };
        this.objects.set(o.label, view);
      }
      view.group.visible = Boolean(o.obb_vertices_mm);
      if (!o.obb_vertices_mm) continue;
      view.edges.geometry.setFromPoints(boxEdges(o.obb_vertices_mm, o.dims_mm));
      const c = o.sphere.center_mm, r = o.sphere.radius_mm;
      view.sphere.position.set(...c);
      view.sphere.scale.setScalar(r);
      view.triggerZone.position.set(...c);
      view.triggerZone.scale.setScalar(r + trigger);
      view.text.position.set(c[0], c[1], c[2] + r + 20);
      const what = `${o.label}${o.is_hand ? ` (hand, trigger ${trigger.toFixed(0)} mm)` : ""}${o.lost ? " (LOST)" : ""}`;
      setLabel(view.text, what);
    }
    for (const [name, view] of this.objects) {
      if (!seen.has(name)) { this.scene.remove(view.group); disposeTree(view.group); this.objects.delete(name); }
    }
  }

  updateCatheter(c) {
    const plan = c && c.plan;
    if (!plan) { if (this.catheter) this.catheter.group.visible = false; return; }
    if (!this.catheter) {
      const group = new THREE.Group();
      const coilAxis = new THREE.ArrowHelper(new THREE.Vector3(0, 0, 1), new THREE.Vector3(), 100, 0xe1a95f, 24, 14);
      const tipDirection = new THREE.ArrowHelper(new THREE.Vector3(1, 0, 0), new THREE.Vector3(), 60, 0x7bed9f, 14, 8);
      const field = new THREE.ArrowHelper(new THREE.Vector3(1, 0, 0), new THREE.Vector3(), 60, 0x48dbfb, 14, 8);
      const tip = new THREE.Mesh(new THREE.SphereGeometry(5, 12, 8), new THREE.MeshBasicMaterial({ color: 0x7bed9f }));
      const bend = new THREE.Line(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: 0x7bed9f }));
      const text = label("", "label3d");
      group.add(coilAxis, tipDirection, field, tip, bend, text);
      this.scene.add(group);
      this.catheter = { group, coilAxis, tipDirection, field, tip, bend, text };
    }
    const v = this.catheter;
    v.group.visible = true;
    const coil = new THREE.Vector3(...plan.coil.position_mm), axis = new THREE.Vector3(...plan.coil.axis).normalize();
    const tip = new THREE.Vector3(...plan.tip_mm);
    v.coilAxis.position.copy(coil);
    v.coilAxis.setDirection(axis);
    v.coilAxis.setLength(Math.max(coil.distanceTo(tip), 30), 24, 14);
    v.tip.position.copy(tip);
    v.tipDirection.position.copy(tip);
    v.tipDirection.setDirection(new THREE.Vector3(...plan.tip_direction).normalize());
    if (plan.field_direction) {
      v.field.visible = true;
      v.field.position.copy(tip);
      v.field.setDirection(new THREE.Vector3(...plan.field_direction).normalize());
    } else v.field.visible = false;
    // the segment's predicted bend at the measured current (the coil held where the plan put it)
    const shape = c.predicted_shape_mm || plan.shape_mm;
    v.bend.visible = Boolean(shape && shape.length > 1);
    if (v.bend.visible) {
      v.bend.geometry.setFromPoints(shape.map((p) => new THREE.Vector3(...p)));
      v.bend.computeLineDistances();
      v.shape = shape;
    }
    v.text.position.copy(tip).add(new THREE.Vector3(0, 0, 30));
    const current = c.coil_current_a == null ? "" : `, ${c.coil_current_a.toFixed(2)} A`;
    const angle = c.predicted_angle_deg == null ? "" : `, tip ${c.predicted_angle_deg.toFixed(1)}°`;
    const mt = c.field_mt == null ? "" : `, ${c.field_mt.toFixed(1)} mT`;
    setLabel(v.text, `catheter tip${angle}${current}${mt}`);
  }

  // ---- the registration's points, as the automatic run samples them ---------------------------------

  showRegistration(points) {
    const key = JSON.stringify(points);
    if (this.registration && this.registration.key === key) return;
    if (this.registration) { this.scene.remove(this.registration.group); disposeTree(this.registration.group); }
    const group = new THREE.Group();
    points.forEach((p, i) => {
      const dot = new THREE.Mesh(new THREE.SphereGeometry(10, 12, 8), new THREE.MeshBasicMaterial({ color: 0x48dbfb }));
      dot.position.set(...p);
      const text = label(`#${i + 1}`, "label3d");
      text.position.set(p[0], p[1], p[2] + 25);
      group.add(dot, text);
    });
    this.scene.add(group);
    this.registration = { group, key, points: points.length };
    this.requestRender();
  }

  // ---- a deflection's plan, before it is confirmed ------------------------------------------------

  showPreview(plan) {
    this.clearPreview();
    const group = new THREE.Group();
    const coil = new THREE.Vector3(...plan.coil.position_mm), tip = new THREE.Vector3(...plan.tip_mm);
    const axis = new THREE.Vector3(...plan.coil.axis).normalize();
    const arrow = new THREE.ArrowHelper(axis, coil, Math.max(coil.distanceTo(tip), 30), 0xffffff, 24, 14);
    const body = new THREE.Mesh(new THREE.CylinderGeometry(45, 45, 120, 24).rotateX(Math.PI / 2),
                                new THREE.MeshBasicMaterial({ color: 0xffffff, transparent: true, opacity: 0.25 }));
    body.position.copy(coil).addScaledVector(axis, -60);  // the coil behind its face
    body.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), axis);
    const direction = new THREE.ArrowHelper(new THREE.Vector3(...plan.tip_direction).normalize(), tip, 60, 0xffffff, 14, 8);
    if (plan.shape_mm && plan.shape_mm.length > 1) {  // the bend the plan predicts, dashed until it is real
      const bend = new THREE.Line(new THREE.BufferGeometry().setFromPoints(plan.shape_mm.map((p) => new THREE.Vector3(...p))),
                                  new THREE.LineDashedMaterial({ color: 0xffffff, dashSize: 5, gapSize: 3 }));
      bend.computeLineDistances();
      group.add(bend);
    }
    const text = label(`preview: ${plan.current_a.toFixed(2)} A, tip ${plan.predicted_angle_deg.toFixed(1)}°`, "label3d strong");
    text.position.copy(coil).add(new THREE.Vector3(0, 0, 60));
    group.add(arrow, body, direction, text);
    this.scene.add(group);
    this.preview = { group, plan };
    this.requestRender();
  }

  clearPreview() {
    if (!this.preview) return;
    this.scene.remove(this.preview.group);
    disposeTree(this.preview.group);
    this.preview = null;
    this.requestRender();
  }

  // ---- the target gizmo: drag a position in 3D; nothing is sent until the form's move ----------

  startGizmo(position, onChange) {
    this.stopGizmo();
    const marker = new THREE.Mesh(new THREE.SphereGeometry(22, 16, 12),
                                  new THREE.MeshBasicMaterial({ color: 0xffffff, transparent: true, opacity: 0.5 }));
    marker.position.set(...position);
    const gizmo = new TransformControls(this.camera, this.labels.domElement);
    gizmo.setMode("translate");
    gizmo.setSize(0.8);
    gizmo.attach(marker);
    gizmo.addEventListener("dragging-changed", (event) => { this.controls.enabled = !event.value; });
    gizmo.addEventListener("objectChange", () => onChange(marker.position.toArray().map((v) => Math.round(v))));
    gizmo.addEventListener("change", () => this.requestRender());
    const helper = gizmo.getHelper();
    this.scene.add(marker, helper);
    this.gizmo = { gizmo, helper, marker, onChange };
    this.requestRender();
  }

  moveGizmo(position) {  // as a drag would (the tests; a keyboard nudge)
    if (!this.gizmo) return;
    this.gizmo.marker.position.set(...position);
    this.gizmo.gizmo.dispatchEvent({ type: "objectChange" });
    this.requestRender();
  }

  gizmoHandle(axis = "X") {  // where the gizmo's handle for an axis is on screen (client px): a test drags it
    if (!this.gizmo) return null;
    this.render();  // the handles are sized for the camera's distance as they are drawn
    const picker = this.gizmo.gizmo._gizmo.picker.translate;  // the invisible shapes the pointer hits
    const handle = picker.children.find((child) => child.name === axis);
    if (!handle) return null;
    // three.js bakes a handle's offset into its geometry: its middle is its geometry's
    if (!handle.geometry.boundingBox) handle.geometry.computeBoundingBox();
    const at = handle.geometry.boundingBox.getCenter(new THREE.Vector3()).applyMatrix4(handle.matrixWorld)
      .project(this.camera);
    const rect = this.labels.domElement.getBoundingClientRect();
    return { x: rect.left + (at.x + 1) / 2 * rect.width, y: rect.top + (1 - at.y) / 2 * rect.height };
  }

  stopGizmo() {
    if (!this.gizmo) return;
    const { gizmo, helper, marker } = this.gizmo;
    gizmo.detach();
    gizmo.dispose();
    this.scene.remove(helper, marker);
    disposeTree(marker);
    this.gizmo = null;
    this.controls.enabled = true;
    this.requestRender();
  }

  // ---- for the tests and the bench ------------------------------------------------------------

  describe() {
    const arms = {};
    for (const [name, v] of this.arms) {
      arms[name] = { parts: v.parts.map((m) => m.userData.kind), target: v.ghost.visible,
                     target_mm: v.ghost.visible ? v.ghost.position.toArray() : null, pair: v.pairLine.visible,
                     tcp_mm: v.tcp.position.toArray(), label: v.name.element.textContent };
    }
    const bodies = {};
    for (const [name, v] of this.bodies) bodies[name] = v.look;
    const objects = {};
    for (const [name, v] of this.objects) objects[name] = { shown: v.group.visible, label: v.text.element.textContent };
    const c = this.catheter;
    return { arms, bodies, objects, catheter: Boolean(c && c.group.visible),
             bend_mm: c && c.group.visible && c.bend.visible ? c.shape : null,
             frames: this.frames, renders: this.renders, renderer: this.gpu,
             gizmo: this.gizmo ? this.gizmo.marker.position.toArray() : null,
             cameras: this.cameras ? this.cameras.count : 0,
             registration_points: this.registration ? this.registration.points : 0,
             preview: this.preview ? { coil_mm: this.preview.plan.coil.position_mm,
                                       current_a: this.preview.plan.current_a,
                                       bend_points: (this.preview.plan.shape_mm || []).length } : null };
  }

  pixels() {  // the canvas as drawn now: a checksum and the share of pixels that are not background
    this.render();
    const gl = this.renderer.getContext();
    const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
    const data = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, data);
    const bg = new THREE.Color(BACKGROUND);
    const [br, bgG, bb] = [bg.r * 255, bg.g * 255, bg.b * 255].map(Math.round);
    let drawn = 0, sum = 0;
    for (let i = 0; i < data.length; i += 4) {
      if (Math.abs(data[i] - br) + Math.abs(data[i + 1] - bgG) + Math.abs(data[i + 2] - bb) > 12) drawn += 1;
      sum = (sum * 31 + data[i] + 7 * data[i + 1] + 13 * data[i + 2]) >>> 0;
    }
    return { width: w, height: h, drawn: drawn / (w * h), checksum: sum };
  }
}

function boxEdges(vertices, dims) {  // the 12 edges of a box from its 8 corners (any order)
  const v = vertices.map((p) => new THREE.Vector3(...p));
  const sides = dims.map((d) => Math.max(d, 1e-6));
  const points = [];
  for (let i = 0; i < 8; i++) {
    for (let j = i + 1; j < 8; j++) {
      const d = v[i].distanceTo(v[j]);
      if (sides.some((s) => Math.abs(d - s) <= 1e-3 * s + 1e-3)) points.push(v[i], v[j]);
    }
  }
  return points;
}
