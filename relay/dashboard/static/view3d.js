// The live 3D view: one stick figure per avatar, the floor, the chosen frame's axes and
// the foot contacts, drawn with the vendored three.js.
//
// The view's own subscription asks for a fixed display contract (coords=gltf: X left,
// Y up, Z forward, metres, right-handed, which is three.js's world); positions are
// mapped through the resolved axes the relay echoes, so the drawing stays right even if
// a relay answers with another frame.

import * as THREE from "./vendor/three/three.module.min.js";
import { OrbitControls } from "./vendor/three/OrbitControls.js";

/** Unit vectors, in the three.js (gltf) world, of the direction words of coordinates.md. */
export const DIRECTIONS = {
  left: [1, 0, 0],
  right: [-1, 0, 0],
  up: [0, 1, 0],
  down: [0, -1, 0],
  forward: [0, 0, 1],
  back: [0, 0, -1],
  // Global's words at heading 0: forward is north, right is east.
  north: [0, 0, 1],
  south: [0, 0, -1],
  east: [-1, 0, 0],
  west: [1, 0, 0],
};

const UNIT_SCALE = { m: 1, cm: 0.01, mm: 0.001 };
const AVATAR_COLOURS = [0x5ab0ff, 0xffb454, 0xc78bff, 0xff6f91, 0x7ee0c3, 0xe8e35a];
const CONTACT_COLOUR = 0x2fe07a;
const AXIS_COLOURS = [0xff4040, 0x40d040, 0x4080ff];
const HOME_CAMERA = new THREE.Vector3(2.6, 1.7, 3.6);
const HOME_TARGET = new THREE.Vector3(0, 0.9, 0);
// Frames drawn per second at most (page option ?fps=N): the page must keep up with the
// stream even where WebGL runs in software.
const MAX_FPS = Math.max(1, Math.min(120, Number(new URLSearchParams(window.location.search).get("fps")) || 30));

/** The 3x3 map (rows of the result = three.js axes) from a resolved contract's axes and units. */
export function displayMatrix(subscription) {
  const axes = (subscription && subscription.axes) || ["left", "up", "forward"];
  const scale = UNIT_SCALE[(subscription && subscription.units) || "m"] ?? 1;
  const cols = axes.map((word) => DIRECTIONS[String(word).toLowerCase()] || null);
  if (cols.some((c) => c === null)) return null;
  // world = sum_i p_i * dir(axis_i) * scale
  return (p) => [
    scale * (p[0] * cols[0][0] + p[1] * cols[1][0] + p[2] * cols[2][0]),
    scale * (p[0] * cols[0][1] + p[1] * cols[1][1] + p[2] * cols[2][1]),
    scale * (p[0] * cols[0][2] + p[1] * cols[1][2] + p[2] * cols[2][2]),
  ];
}

function textSprite(text, colour, height = 0.09) {
  const canvas = document.createElement("canvas");
  const ctx = canvas.getContext("2d");
  const font = "bold 40px system-ui, sans-serif";
  ctx.font = font;
  const width = Math.ceil(ctx.measureText(text).width) + 16;
  canvas.width = width;
  canvas.height = 56;
  ctx.font = font;
  ctx.textBaseline = "middle";
  ctx.fillStyle = "rgba(10,14,20,0.55)";
  ctx.fillRect(0, 0, width, 56);
  ctx.fillStyle = colour;
  ctx.fillText(text, 8, 29);
  const texture = new THREE.CanvasTexture(canvas);
  texture.colorSpace = THREE.SRGBColorSpace;
  const material = new THREE.SpriteMaterial({ map: texture, depthTest: false, transparent: true });
  const sprite = new THREE.Sprite(material);
  sprite.scale.set((height * width) / 56, height, 1);
  sprite.renderOrder = 10;
  return sprite;
}

function disposeTree(object) {
  object.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) {
      if (o.material.map) o.material.map.dispose();
      o.material.dispose();
    }
  });
}

class AvatarFigure {
  constructor(index, name, skeleton, scene, shared) {
    this.index = index;
    this.name = name;
    this.skeleton = skeleton;
    this.group = new THREE.Group();
    this.group.name = `avatar-${index}`;
    const colour = AVATAR_COLOURS[index % AVATAR_COLOURS.length];
    this.colour = colour;
    this.jointMaterial = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.5 });
    this.joints = skeleton.bones.map((bone, i) => {
      const finger = i >= 21;
      const mesh = new THREE.Mesh(finger ? shared.smallSphere : shared.sphere, this.jointMaterial);
      mesh.name = bone;
      mesh.visible = false;
      this.group.add(mesh);
      return mesh;
    });
    this.feet = {};
    for (const bone of ["LeftFoot", "RightFoot"]) {
      const i = skeleton.bones.indexOf(bone);
      if (i < 0) continue;
      const material = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.4 });
      this.joints[i].material = material;
      this.feet[bone] = { index: i, material, contact: false };
    }
    const pairs = skeleton.parents.filter((p) => p >= 0).length;
    this.linePositions = new Float32Array(pairs * 6);
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(this.linePositions, 3));
    this.lines = new THREE.LineSegments(
      geometry,
      new THREE.LineBasicMaterial({ color: colour }),
    );
    this.lines.frustumCulled = false;
    this.group.add(this.lines);
    this.label = textSprite(name, `#${colour.toString(16).padStart(6, "0")}`, 0.08);
    this.group.add(this.label);
    this.seq = null;
    this.session = null;
    this.lastDrawn = 0;
    scene.add(this.group);
  }

  apply(frame, toWorld, boneIndex, session) {
    const pos = frame.position;
    if (!Array.isArray(pos)) return;
    for (let k = 0; k < pos.length; k++) {
      const i = boneIndex[k];
      if (i === undefined || i < 0) continue;
      const w = toWorld(pos[k]);
      const joint = this.joints[i];
      joint.position.set(w[0], w[1], w[2]);
      joint.visible = true;
    }
    let n = 0;
    const parents = this.skeleton.parents;
    for (let i = 0; i < parents.length; i++) {
      const p = parents[i];
      if (p < 0) continue;
      const a = this.joints[i].position;
      const b = this.joints[p].position;
      this.linePositions.set([a.x, a.y, a.z, b.x, b.y, b.z], n);
      n += 6;
    }
    this.lines.geometry.attributes.position.needsUpdate = true;
    // Foot contacts: contact = [contactL, contactR] (calc-stream.md section 3).
    if (Array.isArray(frame.contact)) {
      const flags = { LeftFoot: !!frame.contact[0], RightFoot: !!frame.contact[1] };
      for (const [bone, foot] of Object.entries(this.feet)) {
        foot.contact = flags[bone];
        foot.material.color.setHex(foot.contact ? CONTACT_COLOUR : this.colour);
        foot.material.emissive.setHex(foot.contact ? 0x0a5a28 : 0x000000);
        this.joints[foot.index].scale.setScalar(foot.contact ? 1.7 : 1);
      }
    }
    const head = this.skeleton.bones.indexOf("Head");
    if (head >= 0) {
      const h = this.joints[head].position;
      this.label.position.set(h.x, h.y + 0.25, h.z);
    }
    if (frame.name && frame.name !== this.name) this.name = frame.name;
    this.seq = frame.seq;
    this.session = session;
    this.frameT = frame.t;
    this.lastDrawn = performance.now();
  }

  dispose(scene) {
    scene.remove(this.group);
    disposeTree(this.group);
  }
}

export class SkeletonView {
  constructor(container) {
    this.container = container;
    this.avatars = new Map();
    this.pending = new Map();
    this.skeleton = null;
    this.boneIndex = [];
    this.toWorld = (p) => p;
    this.session = null;
    this.paused = false;
    this.follow = true;
    this.framesDrawn = 0;
    this.ok = false;
    this.error = null;
    try {
      // No MSAA: a stick figure does not need it, and software WebGL (a headless browser,
      // a VM) spends most of its time on it.
      this.renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
    } catch (err) {
      this.error = String(err && err.message ? err.message : err);
      return;
    }
    this.ok = true;
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 1.5));
    container.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x10151d);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.02, 200);
    this.camera.position.copy(HOME_CAMERA);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.target.copy(HOME_TARGET);
    this.controls.enableDamping = true;
    this.controls.minDistance = 0.3;
    this.controls.maxDistance = 40;
    this.controls.update();
    this.dirty = true;
    this.lastRender = 0;
    this.renderCount = 0;
    this.controls.addEventListener("change", () => {
      this.dirty = true;
    });
    this.scene.add(new THREE.HemisphereLight(0xdde8ff, 0x223040, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.4);
    sun.position.set(3, 6, 4);
    this.scene.add(sun);
    const grid = new THREE.GridHelper(20, 40, 0x4a5a70, 0x27313f);
    grid.name = "floor-grid";
    this.scene.add(grid);
    this.shared = {
      sphere: new THREE.SphereGeometry(0.028, 12, 8),
      smallSphere: new THREE.SphereGeometry(0.009, 6, 4),
    };
    this.axesGroup = new THREE.Group();
    this.axesGroup.name = "frame-axes";
    this.scene.add(this.axesGroup);
    this.axesInfo = null;
    this.setFrameAxes({ axes: ["left", "up", "forward"], handedness: "right", coords: "gltf" });
    this._resize();
    new ResizeObserver(() => this._resize()).observe(container);
    const loop = () => {
      this._tick();
      requestAnimationFrame(loop);
    };
    requestAnimationFrame(loop);
  }

  _resize() {
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.renderer.domElement.style.width = `${w}px`;
    this.renderer.domElement.style.height = `${h}px`;
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.dirty = true;
  }

  /** A hello on the view's socket: the skeleton and the resolved display contract. */
  setHello(hello) {
    const skel = hello.skeleton || { bones: [], parents: [] };
    const key = JSON.stringify([skel.bones, skel.parents]);
    if (hello.session !== this.session || key !== this.skeletonKey) {
      for (const figure of this.avatars.values()) figure.dispose(this.scene);
      this.avatars.clear();
      this.pending.clear();
    }
    this.session = hello.session;
    this.skeleton = { bones: skel.bones.slice(), parents: skel.parents.slice() };
    this.skeletonKey = key;
    const sub = hello.subscription || {};
    const bones = Array.isArray(sub.bones) ? sub.bones : this.skeleton.bones;
    this.boneIndex = bones.map((b) => (typeof b === "number" ? b : this.skeleton.bones.indexOf(b)));
    this.toWorld = displayMatrix(sub) || ((p) => p);
  }

  pushFrame(frame) {
    if (!this.ok || this.skeleton === null) return;
    this.pending.set(frame.avatar ?? 0, frame);
  }

  /** Draw the axes of the contract the picker chose, labelled with its words. */
  setFrameAxes(subscription) {
    if (!this.ok) return;
    for (const child of [...this.axesGroup.children]) {
      this.axesGroup.remove(child);
      disposeTree(child);
    }
    const axes = (subscription && subscription.axes) || [];
    const info = [];
    const length = 0.6;
    axes.slice(0, 3).forEach((word, i) => {
      const d = DIRECTIONS[String(word).toLowerCase()];
      if (!d) return;
      const dir = new THREE.Vector3(...d);
      const arrow = new THREE.ArrowHelper(dir, new THREE.Vector3(0, 0.002, 0), length, AXIS_COLOURS[i], 0.1, 0.05);
      arrow.name = `axis-${"XYZ"[i]}`;
      this.axesGroup.add(arrow);
      const colour = `#${AXIS_COLOURS[i].toString(16).padStart(6, "0")}`;
      const label = textSprite(`${"XYZ"[i]} ${word}`, colour, 0.075);
      label.position.copy(dir.clone().multiplyScalar(length + 0.14)).add(new THREE.Vector3(0, 0.04, 0));
      label.name = `axis-label-${"XYZ"[i]}`;
      this.axesGroup.add(label);
      info.push({ axis: "XYZ"[i], word: String(word), direction: d });
    });
    this.dirty = true;
    this.axesInfo = {
      coords: subscription && subscription.coords,
      handedness: subscription && subscription.handedness,
      axes: info,
    };
  }

  setPaused(paused) {
    this.paused = paused;
  }

  resetCamera() {
    if (!this.ok) return;
    const first = this.avatars.values().next().value;
    const hips = first ? first.joints[0].position : HOME_TARGET;
    const target = new THREE.Vector3(hips.x, HOME_TARGET.y, hips.z);
    this.controls.target.copy(target);
    this.camera.position.copy(target).add(HOME_CAMERA.clone().sub(HOME_TARGET));
    this.controls.update();
    this.dirty = true;
  }

  _tick() {
    // At most MAX_FPS, and only when something moved.
    const now = performance.now();
    if (now - this.lastRender < 1000 / MAX_FPS) return;
    if (!this.paused && this.pending.size) this.dirty = true;
    if (!this.paused) {
      for (const [index, frame] of this.pending) {
        let figure = this.avatars.get(index);
        if (figure === undefined) {
          figure = new AvatarFigure(index, frame.name || `avatar ${index}`, this.skeleton, this.scene, this.shared);
          this.avatars.set(index, figure);
        }
        figure.apply(frame, this.toWorld, this.boneIndex, this.session);
        this.framesDrawn += 1;
      }
      this.pending.clear();
      if (this.follow) this._follow();
    }
    this.controls.update(); // damping: fires "change" while the camera still glides
    if (!this.dirty) return;
    this.dirty = false;
    this.lastRender = now;
    this.renderCount += 1;
    this.renderer.render(this.scene, this.camera);
  }

  /** Keep every avatar in view: pan to the centre of their hips, back off if they spread. */
  _follow() {
    const hips = [];
    for (const figure of this.avatars.values()) {
      if (figure.joints[0].visible) hips.push(figure.joints[0].position);
    }
    if (!hips.length) return;
    const centre = new THREE.Vector3();
    for (const h of hips) centre.add(h);
    centre.divideScalar(hips.length);
    let spread = 0;
    for (const h of hips) spread = Math.max(spread, Math.hypot(h.x - centre.x, h.z - centre.z));
    const target = this.controls.target;
    const dx = (centre.x - target.x) * 0.08;
    const dz = (centre.z - target.z) * 0.08;
    target.x += dx;
    target.z += dz;
    this.camera.position.x += dx;
    this.camera.position.z += dz;
    // Only ever zooms out, and slowly: a person's zoom is left alone otherwise.
    const offset = this.camera.position.clone().sub(target);
    const need = 2.2 * spread + 2.0;
    if (offset.length() < need) {
      offset.setLength(offset.length() + (need - offset.length()) * 0.05);
      this.camera.position.copy(target).add(offset);
    }
  }

  // ---- read-only views for the page's test hook ----

  /** What is drawn for an avatar: its seq and every joint's world position (three.js). */
  drawn(avatar = 0) {
    const figure = this.avatars.get(avatar);
    if (!figure) return null;
    const v = new THREE.Vector3();
    return {
      avatar,
      name: figure.name,
      seq: figure.seq,
      session: figure.session,
      t: figure.frameT,
      bones: this.skeleton.bones.slice(),
      positions: figure.joints.map((j) => {
        j.getWorldPosition(v);
        return [v.x, v.y, v.z];
      }),
      visible: figure.joints.map((j) => j.visible),
      contacts: Object.fromEntries(Object.entries(figure.feet).map(([b, f]) => [b, f.contact])),
      footColours: Object.fromEntries(
        Object.entries(figure.feet).map(([b, f]) => [b, f.material.color.getHex()]),
      ),
    };
  }

  /** Joint positions in CSS pixels of the page, as the camera projects them now. */
  screenPositions(avatar = 0) {
    const figure = this.avatars.get(avatar);
    if (!figure) return null;
    this.camera.updateMatrixWorld();
    const rect = this.renderer.domElement.getBoundingClientRect();
    const v = new THREE.Vector3();
    return figure.joints.map((j) => {
      j.getWorldPosition(v);
      v.project(this.camera);
      return {
        x: rect.left + ((v.x + 1) / 2) * rect.width,
        y: rect.top + ((1 - v.y) / 2) * rect.height,
        onScreen: v.z > -1 && v.z < 1 && Math.abs(v.x) <= 1 && Math.abs(v.y) <= 1,
      };
    });
  }

  avatarIndices() {
    return [...this.avatars.keys()];
  }
}
