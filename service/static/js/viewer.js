// The 3D view: two point clouds (input, cleaned) in one WebGL canvas, side by side or one at
// a time, sharing one camera (so the halves always show the same view) driven by orbit
// controls. Frames are drawn on demand (camera moves, new data, resize), not in a loop.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const SIDES = ["input", "result"];

export class Viewer {
  constructor(element, canvas) {
    this.element = element;
    // preserveDrawingBuffer: the canvas can be read back (tests, screenshots) after a frame.
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    // Colours are written as given (the same values as the CSS legend), not colour-managed.
    this.renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
    const background = new THREE.Color().setRGB(0x14 / 255, 0x18 / 255, 0x1d / 255, THREE.LinearSRGBColorSpace);
    this.renderer.setClearColor(background);
    this.camera = new THREE.PerspectiveCamera(45, 1, 1e-3, 1e3);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.listenToKeyEvents(canvas); // arrow keys pan when the canvas has focus
    this.controls.addEventListener("change", () => this.requestRender());
    this.material = new THREE.PointsMaterial({ size: 2, vertexColors: true, sizeAttenuation: false });
    // Removed points are drawn a second time, larger and over everything: a few hundred red
    // points among 40k would otherwise hide behind the surface or in its speckle.
    this.overlayMaterial = new THREE.PointsMaterial({
      size: 4, vertexColors: true, sizeAttenuation: false, depthTest: false,
    });
    this.scenes = { input: new THREE.Scene(), result: new THREE.Scene() };
    this.points = { input: null, result: null };
    this.overlays = { input: null, result: null };
    this.mode = "side";
    this.pending = false;
    new ResizeObserver(() => this.requestRender()).observe(element);
  }

  /**
   * Show `view` (from clouds.thin) with `colours` (rgb per point) on one side, and again on
   * top the points where `emphasis` (one flag per point, optional) is set; null clears it.
   */
  setCloud(side, view, colours, emphasis = null) {
    for (const layer of [this.points, this.overlays]) {
      if (layer[side]) {
        this.scenes[side].remove(layer[side]);
        layer[side].geometry.dispose();
        layer[side] = null;
      }
    }
    if (view) {
      this.points[side] = this.#add(side, view.positions, colours, this.material);
      if (emphasis) this.overlays[side] = this.#addSubset(side, view.positions, colours, emphasis);
    }
    this.element.dataset[`${side}Drawn`] = view ? String(view.index.length) : "0";
    this.element.dataset[`${side}Points`] = view ? String(view.total) : "0";
    this.element.dataset[`${side}Stride`] = view ? String(view.stride) : "1";
    this.element.dataset.state = this.points.result ? "result" : this.points.input ? "input" : "empty";
    this.requestRender();
  }

  #add(side, positions, colours, material) {
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
    geometry.setAttribute("color", new THREE.BufferAttribute(colours, 3));
    geometry.computeBoundingSphere();
    const points = new THREE.Points(geometry, material);
    this.scenes[side].add(points);
    return points;
  }

  #addSubset(side, positions, colours, emphasis) {
    const picked = [];
    for (let j = 0; j < emphasis.length; j++) if (emphasis[j]) picked.push(j);
    if (!picked.length) return null;
    const p = new Float32Array(3 * picked.length);
    const c = new Float32Array(3 * picked.length);
    picked.forEach((j, k) => {
      p.set(positions.subarray(3 * j, 3 * j + 3), 3 * k);
      c.set(colours.subarray(3 * j, 3 * j + 3), 3 * k);
    });
    return this.#add(side, p, c, this.overlayMaterial);
  }

  setColours(side, colours) {
    const points = this.points[side];
    if (!points) return;
    points.geometry.setAttribute("color", new THREE.BufferAttribute(colours, 3));
    this.requestRender();
  }

  /** Point the camera at the clouds (both share one frame: the input's centre is 0). */
  frame() {
    const shown = SIDES.map((s) => this.points[s]).filter(Boolean);
    if (!shown.length) return;
    const radius = Math.max(...shown.map((p) => p.geometry.boundingSphere.radius), 1e-9);
    const centre = shown[0].geometry.boundingSphere.center;
    const distance = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2));
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.position.set(centre.x, centre.y, centre.z + distance);
    this.camera.up.set(0, 1, 0);
    this.controls.target.copy(centre);
    this.controls.update();
    this.requestRender();
  }

  setMode(mode) {
    this.mode = mode;
    this.element.dataset.mode = mode;
    this.requestRender();
  }

  setPointSize(pixels) {
    this.material.size = pixels;
    this.overlayMaterial.size = pixels + 2;
    this.requestRender();
  }

  /** Which sides are on screen: the chosen one, or side by side those that have a cloud. */
  visibleSides() {
    if (this.mode !== "side") return [this.mode];
    const loaded = SIDES.filter((side) => this.points[side]);
    return loaded.length ? loaded : SIDES;
  }

  requestRender() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.render();
    });
  }

  render() {
    const { clientWidth: width, clientHeight: height } = this.element;
    if (!width || !height) return;
    const r = this.renderer;
    r.setSize(width, height, false);
    r.setScissorTest(true);
    r.setViewport(0, 0, width, height);
    r.setScissor(0, 0, width, height);
    r.clear();
    const sides = this.visibleSides();
    const w = width / sides.length;
    this.camera.aspect = w / height;
    this.camera.updateProjectionMatrix();
    sides.forEach((side, k) => {
      r.setViewport(k * w, 0, w, height);
      r.setScissor(k * w, 0, w, height);
      r.render(this.scenes[side], this.camera);
    });
    r.setScissorTest(false);
    this.element.dataset.frames = String(Number(this.element.dataset.frames || 0) + 1);
  }
}
