// The 3D view: object points coloured by instance (or by a text query's similarity), oriented boxes, predicate
// edges with labels, the camera trajectory. Each layer is one draw call whatever the map's size; the view
// renders on demand (a camera move, new data) and continuously only while it spins.
import {
  BufferAttribute,
  BufferGeometry,
  Color,
  GridHelper,
  Group,
  Line,
  LineBasicMaterial,
  LineSegments,
  PerspectiveCamera,
  Points,
  PointsMaterial,
  Raycaster,
  Scene,
  Sphere,
  Vector2,
  Vector3,
  WebGLRenderer,
  Box3,
} from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { CSS2DObject, CSS2DRenderer } from "three/addons/renderers/CSS2DRenderer.js";

import { CHANGE_COLORS, PREDICATE_COLORS, instanceColor, turbo } from "./colors.js";

const LABEL_MAX = 30;
const QUIET = new Set(["CLOSE_BY", "TOUCHING"]);
const DIM = 0.28;
const BOX_EDGES = [0, 1, 1, 2, 2, 3, 3, 0, 4, 5, 5, 6, 6, 7, 7, 4, 0, 4, 1, 5, 2, 6, 3, 7];

function decodePoints(b64) {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Float32Array(bytes.buffer);
}

function boxCorners(obb) {
  const [cx, cy, cz] = obb.center;
  const [l, w, h] = obb.size;
  const c = Math.cos(obb.yaw);
  const s = Math.sin(obb.yaw);
  const out = [];
  for (const dz of [-h / 2, h / 2]) {
    for (const [a, b] of [[-l / 2, -w / 2], [l / 2, -w / 2], [l / 2, w / 2], [-l / 2, w / 2]]) {
      out.push(cx + a * c - b * s, cy + a * s + b * c, cz + dz);
    }
  }
  return out;
}

function lineMaterial(opts = {}) {
  return new LineBasicMaterial({ vertexColors: true, transparent: true, opacity: 0.9, ...opts });
}

export class MapView {
  constructor(canvas, container) {
    this.canvas = canvas;
    this.container = container;
    // No multisampling: it costs more than the view gains from it (points, thin lines), most of all in a
    // software renderer (headless Chromium here: 2.4 -> 3.9 frames/s at 100,000 points).
    this.renderer = new WebGLRenderer({ canvas, antialias: false });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new Scene();
    this.scene.background = new Color(0x14171c);
    this.camera = new PerspectiveCamera(50, 1, 0.01, 2000);
    this.camera.up.set(0, 0, 1);
    this.camera.position.set(4, -4, 3);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.screenSpacePanning = true;
    this.controls.addEventListener("change", () => this.requestRender());
    this.labels = new CSS2DRenderer();
    Object.assign(this.labels.domElement.style, { position: "absolute", left: "0", top: "0", pointerEvents: "none" });
    container.appendChild(this.labels.domElement);
    this.grid = new GridHelper(20, 40, 0x3a4250, 0x262b34);
    this.grid.rotation.x = Math.PI / 2;
    this.scene.add(this.grid);
    this.layers = { points: null, boxes: null, edges: null, labels: [], trajectory: null };
    this.visible = { points: true, boxes: true, edges: true, labels: true, trajectory: true };
    this.objects = [];
    this.index = new Map();
    this.highlight = null;
    this.heat = null;
    this.selected = null;
    this.spin = false;
    this.fps = null;
    this._frames = [];
    this._pending = false;
    this._raycaster = new Raycaster();
    this._bindPicking();
    new ResizeObserver(() => this._resize()).observe(container);
    this._resize();
  }

  // ------------------------------------------------------------------ data

  setScene(scene) {
    const keepCamera = this.objects.length > 0;
    this._clear();
    this.voxelSize = scene.voxel_size;
    this.objects = scene.objects;
    this.index = new Map(scene.objects.map((o, i) => [o.id, i]));
    const pos = decodePoints(scene.points);
    const n = pos.length / 3;
    this.pointObject = new Int32Array(n);
    let k = 0;
    scene.objects.forEach((o, i) => {
      this.pointObject.fill(i, k, k + o.n_points);
      k += o.n_points;
    });
    const pg = new BufferGeometry();
    pg.setAttribute("position", new BufferAttribute(pos, 3));
    pg.setAttribute("color", new BufferAttribute(new Float32Array(n * 3), 3));
    const thinning = n > 0 ? Math.sqrt(Math.max(1, scene.n_voxels / n)) : 1;
    // Thinned points are drawn larger so that surfaces stay closed, up to 1.5 times (software renderers pay
    // for every covered pixel).
    const size = scene.voxel_size * 1.4 * Math.min(1.5, thinning);
    this.layers.points = new Points(pg, new PointsMaterial({ size, vertexColors: true, sizeAttenuation: true }));
    this._raycaster.params.Points.threshold = size * 0.75;

    const boxed = scene.objects.filter((o) => o.obb.size.some((v) => v > 0));
    const bpos = new Float32Array(boxed.length * 24 * 3);
    this.boxOf = new Int32Array(boxed.length);
    boxed.forEach((o, j) => {
      this.boxOf[j] = this.index.get(o.id);
      const c = boxCorners(o.obb);
      BOX_EDGES.forEach((v, e) => bpos.set(c.slice(3 * v, 3 * v + 3), (j * 24 + e) * 3));
    });
    const bg = new BufferGeometry();
    bg.setAttribute("position", new BufferAttribute(bpos, 3));
    bg.setAttribute("color", new BufferAttribute(new Float32Array(bpos.length), 3));
    this.layers.boxes = new LineSegments(bg, lineMaterial());

    this.predicates = scene.predicates.filter((p) => this.index.has(p.subject) && this.index.has(p.object));
    const epos = new Float32Array(this.predicates.length * 6);
    const ecol = new Float32Array(this.predicates.length * 6);
    const col = new Color();
    this.predicates.forEach((p, j) => {
      const a = scene.objects[this.index.get(p.subject)].centroid;
      const b = scene.objects[this.index.get(p.object)].centroid;
      epos.set([...a, ...b], j * 6);
      col.set(PREDICATE_COLORS[p.predicate] || "#cccccc");
      ecol.set([col.r, col.g, col.b, col.r * 0.4, col.g * 0.4, col.b * 0.4], j * 6);
    });
    const eg = new BufferGeometry();
    eg.setAttribute("position", new BufferAttribute(epos, 3));
    eg.setAttribute("color", new BufferAttribute(ecol, 3));
    this.layers.edges = new LineSegments(eg, lineMaterial({ opacity: 0.95 }));

    for (const name of ["points", "boxes", "edges"]) {
      this.layers[name].visible = this.visible[name];
      this.scene.add(this.layers[name]);
    }
    this._labelEdges();
    this._recolor();
    if (!keepCamera) this.fit();
    this.requestRender();
  }

  setTrajectory(frames, uptoIdx) {
    this._frames = frames;
    if (this.layers.trajectory) {
      this.scene.remove(this.layers.trajectory);
      this.layers.trajectory.traverse((o) => o.geometry && o.geometry.dispose());
      this.layers.trajectory = null;
    }
    const shown = frames.filter((f) => f.pose && f.frame_idx <= uptoIdx);
    const group = new Group();
    if (shown.length) {
      const path = new Float32Array(shown.length * 3);
      shown.forEach((f, i) => path.set([f.pose[3], f.pose[7], f.pose[11]], i * 3));
      const lg = new BufferGeometry();
      lg.setAttribute("position", new BufferAttribute(path, 3));
      group.add(new Line(lg, new LineBasicMaterial({ color: 0x8a93a3, transparent: true, opacity: 0.8 })));
      group.add(this._frustum(shown[shown.length - 1].pose));
    }
    group.visible = this.visible.trajectory;
    this.layers.trajectory = group;
    this.scene.add(group);
    this.requestRender();
  }

  // Pinhole frustum of a camera-to-world pose (OpenCV axes: x right, y down, z forward).
  _frustum(T) {
    const c = [T[3], T[7], T[11]];
    const d = 0.18;
    const corner = (x, y) => [0, 1, 2].map((r) => c[r] + T[4 * r] * x * d + T[4 * r + 1] * y * d + T[4 * r + 2] * d);
    const q = [corner(-0.6, -0.45), corner(0.6, -0.45), corner(0.6, 0.45), corner(-0.6, 0.45)];
    const v = [];
    for (let i = 0; i < 4; i++) v.push(...c, ...q[i], ...q[i], ...q[(i + 1) % 4]);
    const g = new BufferGeometry();
    g.setAttribute("position", new BufferAttribute(new Float32Array(v), 3));
    return new LineSegments(g, new LineBasicMaterial({ color: 0xffffff }));
  }

  // changes: {created: Set, updated: Set, merged: Set} of ids, or null for no highlighting.
  setHighlight(changes) {
    this.highlight = changes;
    this._recolor();
  }

  // scores: Map id -> cosine, or null to go back to instance colours.
  setHeat(scores) {
    this.heat = scores;
    if (scores && scores.size) {
      const v = [...scores.values()];
      this.heatRange = [Math.min(...v), Math.max(...v)];
    }
    this._recolor();
  }

  select(id) {
    this.selected = id && this.index.has(id) ? id : null;
    this._labelEdges();
    this._recolor();
  }

  setLayer(name, on) {
    this.visible[name] = on;
    if (name === "labels") this.layers.labels.forEach((l) => (l.visible = on));
    else if (this.layers[name]) this.layers[name].visible = on;
    this.requestRender();
  }

  setSpin(on) {
    this.spin = on;
    this.controls.autoRotate = on;
    this._fpsFrames = 0;
    this._fpsStart = performance.now();
    if (!on) this.fps = null;
    this.requestRender();
  }

  objectColor(id) {
    const i = this.index.get(id);
    return i === undefined ? null : this._colors ? this._colors[i] : instanceColor(id);
  }

  fit() {
    const box = new Box3();
    if (this.layers.points && this.layers.points.geometry.attributes.position.count) {
      this.layers.points.geometry.computeBoundingBox();
      box.copy(this.layers.points.geometry.boundingBox);
    } else {
      for (const o of this.objects) box.expandByPoint(new Vector3(...o.centroid));
    }
    if (box.isEmpty()) return;
    const sphere = box.getBoundingSphere(new Sphere());
    const r = Math.max(sphere.radius, 0.5);
    const dir = new Vector3(1, -1.3, 1.0).normalize();
    this.controls.target.copy(sphere.center);
    this.camera.position.copy(sphere.center).addScaledVector(dir, r * 2.4);
    this.camera.near = r / 200;
    this.camera.far = r * 50;
    this.camera.updateProjectionMatrix();
    this.grid.position.set(Math.round(sphere.center.x), Math.round(sphere.center.y), box.min.z);
    this.controls.update();
    this.requestRender();
  }

  // ------------------------------------------------------------------ colours

  _recolor() {
    if (!this.layers.points) return;
    const n = this.objects.length;
    const colors = new Array(n);
    const [lo, hi] = this.heatRange || [0, 1];
    for (let i = 0; i < n; i++) {
      const id = this.objects[i].id;
      const c = new Color();
      if (this.heat) {
        const s = this.heat.get(id);
        if (s === undefined) c.setRGB(0.15, 0.15, 0.15);
        else turbo(hi > lo ? (s - lo) / (hi - lo) : 1, c);
      } else {
        instanceColor(id, c);
        if (this.highlight && !this._changed(id)) c.multiplyScalar(DIM);
      }
      colors[i] = c;
    }
    this._colors = colors;
    const pc = this.layers.points.geometry.attributes.color;
    for (let p = 0; p < this.pointObject.length; p++) {
      const c = colors[this.pointObject[p]];
      pc.array[3 * p] = c.r;
      pc.array[3 * p + 1] = c.g;
      pc.array[3 * p + 2] = c.b;
    }
    pc.needsUpdate = true;
    const bc = this.layers.boxes.geometry.attributes.color;
    const tmp = new Color();
    for (let j = 0; j < this.boxOf.length; j++) {
      const id = this.objects[this.boxOf[j]].id;
      this._boxColor(id, colors[this.boxOf[j]], tmp);
      for (let e = 0; e < 24; e++) bc.array.set([tmp.r, tmp.g, tmp.b], (j * 24 + e) * 3);
    }
    bc.needsUpdate = true;
    this.requestRender();
  }

  _changed(id) {
    const h = this.highlight;
    return h.created.has(id) || h.updated.has(id) || h.merged.has(id);
  }

  _boxColor(id, base, out) {
    if (id === this.selected) return out.set(CHANGE_COLORS.selected);
    if (this.highlight && !this.heat) {
      if (this.highlight.merged.has(id)) return out.set(CHANGE_COLORS.merged);
      if (this.highlight.created.has(id)) return out.set(CHANGE_COLORS.created);
      if (this.highlight.updated.has(id)) return out.set(CHANGE_COLORS.updated);
      return out.setRGB(0.22, 0.24, 0.28);
    }
    return out.copy(base).multiplyScalar(0.8);
  }

  _labelEdges() {
    for (const l of this.layers.labels) {
      this.scene.remove(l);
      l.element.remove();
    }
    this.layers.labels = [];
    if (!this.predicates) return;
    // The selected object's relations first, then support and containment by score; proximity relations
    // (CLOSE_BY, TOUCHING: the most numerous) are labelled only for the selected object.
    const touching = (p) => p.subject === this.selected || p.object === this.selected;
    const chosen = this.predicates
      .filter((p) => touching(p) || !QUIET.has(p.predicate))
      .sort((a, b) => touching(b) - touching(a) || (b.score || 0) - (a.score || 0))
      .slice(0, LABEL_MAX);
    for (const p of chosen) {
      const a = this.objects[this.index.get(p.subject)].centroid;
      const b = this.objects[this.index.get(p.object)].centroid;
      const el = document.createElement("div");
      el.className = "edge-label";
      el.textContent = p.predicate.toLowerCase().replace("_", " ");
      el.style.borderLeft = `3px solid ${PREDICATE_COLORS[p.predicate] || "#ccc"}`;
      const label = new CSS2DObject(el);
      label.position.set((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, (a[2] + b[2]) / 2);
      label.visible = this.visible.labels;
      this.scene.add(label);
      this.layers.labels.push(label);
    }
    this.requestRender();
  }

  // ------------------------------------------------------------------ picking

  _bindPicking() {
    let down = null;
    this.canvas.addEventListener("pointerdown", (e) => (down = [e.clientX, e.clientY]));
    this.canvas.addEventListener("pointerup", (e) => {
      if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;
      const id = this.pick(e.clientX, e.clientY);
      if (this.onPick) this.onPick(id);
    });
  }

  // The object under a point of the window (client pixels), or null.
  pick(x, y) {
    if (!this.layers.points) return null;
    const r = this.canvas.getBoundingClientRect();
    const ndc = new Vector2(((x - r.left) / r.width) * 2 - 1, -((y - r.top) / r.height) * 2 + 1);
    this._raycaster.setFromCamera(ndc, this.camera);
    const hit = this._raycaster.intersectObject(this.layers.points, false)[0];
    return hit ? this.objects[this.pointObject[hit.index]].id : null;
  }

  // Where an object's centre appears in the window (client pixels), for tests and tooltips.
  screenPosition(id) {
    const i = this.index.get(id);
    if (i === undefined) return null;
    const v = new Vector3(...this.objects[i].centroid).project(this.camera);
    const r = this.canvas.getBoundingClientRect();
    return { x: r.left + ((v.x + 1) / 2) * r.width, y: r.top + ((1 - v.y) / 2) * r.height };
  }

  // ------------------------------------------------------------------ rendering

  requestRender() {
    if (this._pending) return;
    this._pending = true;
    requestAnimationFrame(() => this._frame());
  }

  _frame() {
    this._pending = false;
    if (this.spin) this.controls.update();
    this.renderer.render(this.scene, this.camera);
    this.labels.render(this.scene, this.camera);
    if (this.spin) {
      this._fpsFrames += 1;
      const dt = performance.now() - this._fpsStart;
      if (dt >= 1000) {
        this.fps = (this._fpsFrames * 1000) / dt;
        this._fpsFrames = 0;
        this._fpsStart = performance.now();
        if (this.onFps) this.onFps(this.fps);
      }
      this.requestRender();
    }
  }

  _resize() {
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.labels.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  _clear() {
    for (const name of ["points", "boxes", "edges"]) {
      const o = this.layers[name];
      if (o) {
        this.scene.remove(o);
        o.geometry.dispose();
        o.material.dispose();
        this.layers[name] = null;
      }
    }
  }
}
