// polarface viewer: loads data/scene.json, data/mesh.bin, data/tex/*.bin (polarface/viewer/data.py) and
// draws the head with the project's BRDF (shading.js). Query parameters (lengths in the capture's units,
// as render requests; the page multiplies them by scene_scale):
//   w, h           canvas size in pixels (default: the window)
//   eye, target    camera position and look-at point, "x,y,z" (default: in front of the head)
//   up             camera up, "x,y,z" (default 0,1,0); fov: vertical field of view in degrees (default 30)
//   light          "camera" (default: at the camera) or "x,y,z" (a fixed position)
//   exposure       linear multiplier (default 1); polarization: parallel (default) | cross
//   diffuse, specular, ambient, normalmap: 0 to switch a term or the normal map off
//   filtering      trilinear (default) | bilinear;  ui: 0 hides the panel
// window.__polarface becomes {ready: true, ...} once a frame has been drawn ({error} on failure).
import * as THREE from 'three';
import { OrbitControls } from './vendor/three/OrbitControls.js';
import { vertexShader, fragmentShader } from './shading.js';

const q = new URLSearchParams(location.search);
const vec = (key, fallback) => (q.has(key) ? q.get(key).split(',').map(Number) : fallback);
const flag = (key) => q.get(key) !== '0';
const $ = (id) => document.getElementById(id);

async function fetchOk(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r;
}

function makeTexture(buffer, sizes, bilinear) {
  const all = new Uint16Array(buffer);
  let off = 0;
  const mipmaps = sizes.map(([w, h]) => {
    const m = { data: all.subarray(off, off + w * h * 4), width: w, height: h };
    off += w * h * 4;
    return m;
  });
  const tex = new THREE.DataTexture(mipmaps[0].data, sizes[0][0], sizes[0][1], THREE.RGBAFormat, THREE.HalfFloatType);
  tex.mipmaps = mipmaps;
  tex.generateMipmaps = false;
  tex.minFilter = bilinear ? THREE.LinearFilter : THREE.LinearMipmapLinearFilter;
  tex.magFilter = THREE.LinearFilter;
  tex.wrapS = tex.wrapT = THREE.ClampToEdgeWrapping;
  tex.flipY = false;
  tex.colorSpace = THREE.NoColorSpace;
  tex.needsUpdate = true;
  return tex;
}

async function main() {
  const info = await (await fetchOk('data/scene.json')).json();
  const mat = info.material;
  const S = mat.scene_scale;
  const W = Number(q.get('w')) || window.innerWidth;
  const H = Number(q.get('h')) || window.innerHeight;
  if (q.get('ui') === '0') $('panel').style.display = 'none';

  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(W, H);
  renderer.setClearColor(0x000000, 1);
  renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
  let shaderError = null;
  renderer.debug.onShaderError = (gl, program, vs, fs) => {
    shaderError = `shader: ${gl.getShaderInfoLog(fs) || ''} ${gl.getShaderInfoLog(vs) || ''} ${gl.getProgramInfoLog(program) || ''}`;
  };
  document.body.appendChild(renderer.domElement);

  const mesh = new Float32Array(await (await fetchOk('data/mesh.bin')).arrayBuffer());
  const stride = info.mesh.floats_per_corner;
  const ib = new THREE.InterleavedBuffer(mesh, stride);
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.InterleavedBufferAttribute(ib, 3, 0));
  geometry.setAttribute('normal', new THREE.InterleavedBufferAttribute(ib, 3, 3));
  geometry.setAttribute('tangent3', new THREE.InterleavedBufferAttribute(ib, 3, 6));
  geometry.setAttribute('tsign', new THREE.InterleavedBufferAttribute(ib, 1, 9));
  geometry.setAttribute('uv', new THREE.InterleavedBufferAttribute(ib, 2, 10));

  const bilinear = q.get('filtering') === 'bilinear';
  const maps = {};
  for (const name of ['diffuse_albedo', 'specular_gain', 'normal', 'ambient']) {
    const buf = await (await fetchOk(`data/tex/${name}.bin`)).arrayBuffer();
    maps[name] = makeTexture(buf, info.textures[name], bilinear);
  }
  const uniforms = {
    albedoMap: { value: maps.diffuse_albedo }, gainMap: { value: maps.specular_gain },
    normalMap: { value: maps.normal }, ambientMap: { value: maps.ambient },
    lightPos: { value: new THREE.Vector3() },
    lightRGB: { value: new THREE.Vector3(mat.light_intensity, mat.light_intensity, mat.light_intensity) },
    diffuseScale: { value: new THREE.Vector3(...mat.diffuse_scale_parallel) },
    alpha: { value: mat.roughness_blend }, lambertBlend: { value: mat.diffuse_lambert_blend ?? 0.0 },
    p1: { value: mat.lobe_exponents[0] }, p2: { value: mat.lobe_exponents[1] },
    f0: { value: mat.f0 }, exposure: { value: 1 },
    lobesNormalized: { value: mat.lobes_normalized ? 1 : 0 },
    parallel: { value: q.get('polarization') === 'cross' ? 0 : 1 },
    useDiffuse: { value: flag('diffuse') ? 1 : 0 }, useSpecular: { value: flag('specular') ? 1 : 0 },
    useAmbient: { value: flag('ambient') ? 1 : 0 }, useNormalMap: { value: flag('normalmap') ? 1 : 0 },
    bilinear: { value: bilinear ? 1 : 0 },
  };
  const material = new THREE.ShaderMaterial({
    glslVersion: THREE.GLSL3, uniforms, vertexShader, fragmentShader, side: THREE.DoubleSide,
  });
  const scene = new THREE.Scene();
  scene.add(new THREE.Mesh(geometry, material));

  const lo = new THREE.Vector3(...info.mesh.bbox_min), hi = new THREE.Vector3(...info.mesh.bbox_max);
  // The head: the synthetic captures centre it at the origin (a bust's shoulders lie below); else the box.
  const originInside = [0, 1, 2].every((i) => lo.getComponent(i) < 0 && hi.getComponent(i) > 0);
  // (the chin lies farther below the origin than the crown above: look a little lower, frame 1.2x).
  const centre = originInside ? new THREE.Vector3(0, -0.15 * hi.y, 0) : lo.clone().add(hi).multiplyScalar(0.5);
  const half = originInside ? 1.2 * hi.y : Math.max(hi.y - lo.y, hi.x - lo.x) / 2;
  const fov = Number(q.get('fov') || 30);
  const dist = 1.25 * half / Math.tan(THREE.MathUtils.degToRad(fov) / 2);
  // Default exposure: a mid-grey skin (k_d ~ 0.5) facing the flash at `dist` comes out near 0.5.
  uniforms.exposure.value = q.has('exposure') ? Number(q.get('exposure')) : 3 * dist * dist / mat.light_intensity;
  const camera = new THREE.PerspectiveCamera(fov, W / H, 0.01 * half, 100 * dist);
  const target = q.has('target') ? new THREE.Vector3(...vec('target').map((v) => v * S)) : centre.clone();
  const eye = q.has('eye') ? new THREE.Vector3(...vec('eye').map((v) => v * S)) : centre.clone().add(new THREE.Vector3(0, 0, dist));
  camera.up.set(...vec('up', [0, 1, 0]));
  camera.position.copy(eye);
  camera.lookAt(target);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(target);
  controls.update();

  const fixedLight = q.has('light') && q.get('light') !== 'camera' ? new THREE.Vector3(...vec('light').map((v) => v * S)) : null;
  // UI state from the query, then kept in sync with the panel.
  $('diffuse').checked = flag('diffuse'); $('specular').checked = flag('specular');
  $('ambient').checked = flag('ambient'); $('normalmap').checked = flag('normalmap');
  $('polarization').value = uniforms.parallel.value ? 'parallel' : 'cross';
  $('lightmode').value = fixedLight ? 'moved' : 'camera';
  $('exposure').value = Math.log2(uniforms.exposure.value);
  $('ev').textContent = Number($('exposure').value).toFixed(1);
  let lightFromSliders = false;

  function lightPosition() {
    if ($('lightmode').value === 'camera') return camera.position;
    if (fixedLight && !lightFromSliders) return fixedLight;
    const az = THREE.MathUtils.degToRad(Number($('azimuth').value));
    const el = THREE.MathUtils.degToRad(Number($('elevation').value));
    return centre.clone().add(new THREE.Vector3(Math.cos(el) * Math.sin(az), Math.sin(el), Math.cos(el) * Math.cos(az)).multiplyScalar(dist));
  }
  function draw() {
    uniforms.lightPos.value.copy(lightPosition());
    renderer.render(scene, camera);
  }
  function fromPanel(ev) {
    if (ev && (ev.target.id === 'azimuth' || ev.target.id === 'elevation')) { lightFromSliders = true; $('lightmode').value = 'moved'; }
    uniforms.useDiffuse.value = $('diffuse').checked ? 1 : 0;
    uniforms.useSpecular.value = $('specular').checked ? 1 : 0;
    uniforms.useAmbient.value = $('ambient').checked ? 1 : 0;
    uniforms.useNormalMap.value = $('normalmap').checked ? 1 : 0;
    uniforms.parallel.value = $('polarization').value === 'parallel' ? 1 : 0;
    uniforms.exposure.value = 2 ** Number($('exposure').value);
    $('ev').textContent = Number($('exposure').value).toFixed(1);
    draw();
  }
  for (const el of document.querySelectorAll('#panel input, #panel select')) el.addEventListener('input', fromPanel);
  controls.addEventListener('change', draw);
  window.addEventListener('resize', () => {
    if (q.has('w')) return;
    renderer.setSize(window.innerWidth, window.innerHeight);
    camera.aspect = window.innerWidth / window.innerHeight;
    camera.updateProjectionMatrix();
    draw();
  });
  $('info').textContent = `${info.run} · ${info.mesh.corners / 3} triangles · maps ${info.textures.diffuse_albedo[0][0]}² · α = ${mat.roughness_blend.toFixed(3)}`;
  draw();
  if (shaderError) throw new Error(shaderError);
  requestAnimationFrame(() => requestAnimationFrame(() => {
    window.__polarface = { ready: true, width: W, height: H, webgl2: renderer.capabilities.isWebGL2 };
  }));
}

main().catch((e) => {
  $('error').textContent = String(e && e.stack ? e.stack : e);
  window.__polarface = { error: String(e) };
});
