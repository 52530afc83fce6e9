// The facefit page: upload photos, follow the fit, orbit the resulting mesh, download or erase it.
// Talks to the same /v1/ API as any client; every error shown is the service's problem document.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const POLL_MS = 400;
const RESULTS = [['mesh.glb', 'mesh (glTF)'], ['report.json', 'report (JSON)'], ['overlay.png', 'overlay (PNG)']];
let apiKey = sessionStorage.getItem('facefit-api-key') || '';
let current = null;  // {id, urls: [object URLs to revoke]}

// ------------------------------------------------------------------ the API
function authHeaders() {
  return apiKey ? { Authorization: `Bearer ${apiKey}` } : {};
}

async function api(method, url, body) {
  const response = await fetch(url, { method, body, headers: authHeaders() });
  if (response.status === 401) askForKey();
  return response;
}

async function problemOf(response) {
  try {
    return await response.json();
  } catch {
    return { title: `HTTP ${response.status}`, detail: response.statusText || 'the server gave no detail' };
  }
}

// ------------------------------------------------------------------ what the page shows
function setStatus(text) { $('status').textContent = text; }

function showProblem(problem) {
  $('problem-title').textContent = problem.title || 'Error';
  $('problem-detail').textContent = problem.detail || '';
  $('problem').hidden = false;
}

function clearProblem() { $('problem').hidden = true; }

function askForKey() {
  $('key-box').hidden = false;
  $('apikey').focus();
}

function showProgress(doc) {
  const p = doc.progress || {};
  $('progress').value = doc.status === 'succeeded' ? 1 : (p.fraction || 0);
  const parts = [];
  if (p.iteration) parts.push(`${p.method === 'sgd' ? 'iteration' : 'generation'} ${p.iteration}`);
  if (p.best_energy != null) parts.push(`energy E = ${Number(p.best_energy).toPrecision(4)}`);
  if (p.evaluations) parts.push(`${p.evaluations} evaluations`);
  $('energy').textContent = parts.join(' · ');
}

// ------------------------------------------------------------------ the 3D view
const viewer = $('viewer');
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
viewer.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1d2127);
scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 1.6));
const keyLight = new THREE.DirectionalLight(0xffffff, 1.8);
keyLight.position.set(0.5, 0.6, 1);
scene.add(keyLight);
const camera = new THREE.PerspectiveCamera(30, 1, 0.1, 10000);
camera.position.set(0, 0, 5);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;
let face = null;
let morph = null;  // {mesh, fitted}: the loaded face's morph targets and their fitted weights

function resize() {
  const { clientWidth: w, clientHeight: h } = viewer;
  renderer.setSize(w, h, false);
  renderer.domElement.style.width = '100%';
  renderer.domElement.style.height = '100%';
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
new ResizeObserver(resize).observe(viewer);
resize();
renderer.setAnimationLoop(() => { controls.update(); renderer.render(scene, camera); });

function showMesh(buffer) {
  return new Promise((resolve, reject) => {
    new GLTFLoader().parse(buffer, '', (gltf) => {
      clearMesh();
      face = gltf.scene;
      scene.add(face);
      showSliders(face);
      // frame the face: y up, z out of the face (the glb's axes), seen from the front
      const box = new THREE.Box3().setFromObject(face);
      const size = box.getSize(new THREE.Vector3()).length();
      const centre = box.getCenter(new THREE.Vector3());
      controls.target.copy(centre);
      camera.near = size / 100;
      camera.far = size * 100;
      camera.position.copy(centre).add(new THREE.Vector3(0, 0, size * 1.6));
      camera.updateProjectionMatrix();
      controls.update();
      renderer.render(scene, camera);
      resolve();
    }, reject);
  });
}

// ------------------------------------------------------------------ the expression sliders
const sliders = () => [...$('expression').querySelectorAll('input[type=range]')];

// mesh.glb's expression components are morph targets, their default weights the fitted expression; a slider at
// 0 is the fit, and adds its direction (mesh.extras.controls, one weight change per target) times its value
function showSliders(root) {
  morph = null;
  root.traverse((o) => {
    if (!morph && o.morphTargetInfluences && o.userData.controls) {
      morph = { mesh: o, fitted: [...o.morphTargetInfluences] };
    }
  });
  let any = false;
  for (const input of sliders()) {
    const d = morph && morph.mesh.userData.controls[input.dataset.control];
    const usable = Array.isArray(d) && d.length === morph.fitted.length;
    input.value = '0';
    input.closest('label').hidden = !usable;
    any = any || usable;
  }
  $('expression').hidden = !any;
}

function applySliders() {
  if (!morph) return;
  const weights = morph.mesh.morphTargetInfluences;
  morph.fitted.forEach((w, i) => { weights[i] = w; });
  for (const input of sliders()) {
    const d = morph.mesh.userData.controls[input.dataset.control];
    if (!Array.isArray(d)) continue;
    const value = Number(input.value);
    d.forEach((x, i) => { weights[i] += value * x; });
  }
}

for (const input of sliders()) input.addEventListener('input', applySliders);
$('as-fitted').addEventListener('click', () => {
  for (const input of sliders()) input.value = '0';
  applySliders();
});
// the current morph target weights, for the browser tests and the console
window.facefit = { get influences() { return morph ? [...morph.mesh.morphTargetInfluences] : null; } };

function clearMesh() {
  morph = null;
  $('expression').hidden = true;
  if (!face) return;
  scene.remove(face);
  face.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) [].concat(o.material).forEach((m) => { if (m.map) m.map.dispose(); m.dispose(); });
  });
  face = null;
}

// ------------------------------------------------------------------ a fit
async function download(url) {
  const response = await api('GET', url);
  if (!response.ok) throw await problemOf(response);
  return response.blob();
}

async function showResult(doc) {
  const glb = await download(doc.links.mesh);
  await showMesh(await glb.arrayBuffer());
  const overlay = await download(doc.links.overlay);
  const overlayUrl = URL.createObjectURL(overlay);
  current.urls.push(overlayUrl);
  $('overlay').src = overlayUrl;
  // several photos: overlay_2.png, … beside the first, and the warning naming a photo of somebody else
  const more = $('more-overlays');
  more.replaceChildren();
  const extra = [];
  for (let k = 2; doc.links[`overlay_${k}`]; k += 1) {
    const blob = await download(doc.links[`overlay_${k}`]);
    const img = document.createElement('img');
    img.src = URL.createObjectURL(blob);
    img.alt = `the fitted face drawn over photo ${k}`;
    current.urls.push(img.src);
    more.appendChild(img);
    extra.push([`overlay_${k}.png`, `overlay of photo ${k} (PNG)`, blob]);
  }
  if (doc.links.neutral) extra.push(['neutral.glb', 'neutral mesh (glTF)', await download(doc.links.neutral)]);
  $('warnings').textContent = (doc.warnings || []).join(' ');
  $('warnings').hidden = !(doc.warnings || []).length;
  const links = $('downloads');
  links.replaceChildren();
  const report = await download(doc.links.report);
  const all = RESULTS.map(([name, label]) => [name, label,
    name === 'mesh.glb' ? glb : name === 'overlay.png' ? overlay : report]).concat(extra);
  for (const [name, label, blob] of all) {
    const a = document.createElement('a');
    a.href = URL.createObjectURL(blob);
    a.download = `${doc.id}-${name}`;
    a.textContent = label;
    current.urls.push(a.href);
    links.appendChild(a);
  }
  $('result').hidden = false;
  $('erase').disabled = false;
}

async function follow(statusUrl) {
  for (;;) {
    const response = await api('GET', statusUrl);
    if (!response.ok) {
      showProblem(await problemOf(response));
      setStatus('failed');
      return;
    }
    const doc = await response.json();
    showProgress(doc);
    if (doc.status === 'succeeded') {
      try {
        await showResult(doc);
      } catch (problem) {
        showProblem(problem.title ? problem : { title: 'Cannot show the result', detail: String(problem) });
        setStatus('failed');
        return;
      }
      setStatus('succeeded');
      return;
    }
    if (doc.status === 'failed') {
      showProblem(doc.error || { title: 'Fit failed', detail: 'the service gave no reason' });
      setStatus('failed');
      return;
    }
    if (doc.status === 'cancelled') {
      setStatus('cancelled');
      return;
    }
    const pct = doc.progress ? ` ${Math.round(100 * (doc.progress.fraction || 0))} %` : '';
    setStatus(`${doc.status}${pct}`);
    await new Promise((r) => setTimeout(r, POLL_MS));
  }
}

function resetResult() {
  if (current) current.urls.forEach((u) => URL.revokeObjectURL(u));
  current = null;
  clearMesh();
  $('result').hidden = true;
  $('overlay').removeAttribute('src');
  $('more-overlays').replaceChildren();
  $('warnings').hidden = true;
  $('downloads').replaceChildren();
  $('progress').value = 0;
  $('energy').textContent = '';
}

async function submit(event) {
  event.preventDefault();
  clearProblem();
  const photos = $('photo').files;
  if (!photos.length) {
    showProblem({ title: 'No photo', detail: 'choose or drop a photo of a face first' });
    return;
  }
  if (!$('key-box').hidden) {
    apiKey = $('apikey').value.trim();
    sessionStorage.setItem('facefit-api-key', apiKey);
    if (!$('limits').textContent) showLimits();
  }
  resetResult();
  const form = new FormData();
  for (const photo of photos) form.append('image', photo, photo.name);  // several photos: several 'image' parts
  const paired = pairLandmarks([...photos], [...$('landmarks').files]);
  if (paired.error) {
    showProblem({ title: 'Landmarks do not match the photos', detail: paired.error });
    return;
  }
  for (const part of paired.parts) {  // one 'landmarks' part per photo, in the photos' order
    if (part === 'detect') form.append('landmarks', 'detect');
    else form.append('landmarks', part, part.name);
  }
  form.append('method', $('method').value);
  form.append('texture', $('texture').value);
  if (photos.length > 1 && $('same-moment').checked) form.append('same_moment', 'true');
  if (photos.length > 1 && $('keep-all-photos').checked) form.append('keep_all_photos', 'true');
  const ga = $('method').value === 'ga';
  for (const name of ga ? ['population', 'generations', 'seed'] : ['iterations', 'seed']) {
    if ($(name).value !== '') form.append(name, $(name).value);
  }
  $('submit').disabled = true;
  setStatus('uploading');
  try {
    const response = await api('POST', '/v1/fits', form);
    if (response.status !== 202) {
      showProblem(await problemOf(response));
      setStatus(`upload refused (HTTP ${response.status}): failed`);
      return;
    }
    const accepted = await response.json();
    current = { id: accepted.id, urls: [] };
    setStatus('queued');
    await follow(accepted.status_url);
  } catch (error) {
    showProblem({ title: 'No answer from the service', detail: String(error) });
    setStatus('failed');
  } finally {
    $('submit').disabled = false;
  }
}

async function erase() {
  if (!current) return;
  $('erase').disabled = true;
  const response = await api('DELETE', `/v1/fits/${current.id}`);
  if (response.status === 204) {
    resetResult();
    setStatus('erased from the server');
  } else {
    showProblem(await problemOf(response));
    $('erase').disabled = false;
  }
}

// ------------------------------------------------------------------ choosing photos
const stem = (file) => file.name.replace(/\.[^.]*$/, '');

// The landmark files of the photos, one entry per photo ('detect' where there is none): matched by
// name when every file names a photo (face.jpg <- face.pts), else in the order chosen. No files: none.
function pairLandmarks(photos, files) {
  if (!files.length) return { parts: [] };
  if (files.every((f) => photos.some((p) => stem(p) === stem(f)))) {
    const byName = new Map(files.map((f) => [stem(f), f]));
    return { parts: photos.map((p) => byName.get(stem(p)) || 'detect') };
  }
  if (files.length > photos.length) {
    return { error: `${files.length} landmark files for ${photos.length} photo(s): choose at most one per photo, ` +
                    'named like its photo (face.jpg, face.pts) or in the same order' };
  }
  return { parts: photos.map((p, i) => files[i] || 'detect') };
}

function listChosen() {
  const list = $('chosen');
  const photos = [...$('photo').files];
  const paired = pairLandmarks(photos, [...$('landmarks').files]);
  list.replaceChildren(...photos.map((f, i) => {
    const li = document.createElement('li');
    const part = paired.parts ? paired.parts[i] : undefined;
    const marks = part === undefined ? '' : part === 'detect' ? ', landmarks detected' : `, landmarks ${part.name}`;
    li.textContent = `${f.name} (${Math.round(f.size / 1024)} kB${marks})`;
    return li;
  }));
  setStatus($('photo').files.length ? 'ready to fit' : 'choose a photo');
}

const drop = $('drop');
drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('over'); });
drop.addEventListener('dragleave', () => drop.classList.remove('over'));
drop.addEventListener('drop', (e) => {
  e.preventDefault();
  drop.classList.remove('over');
  $('photo').files = e.dataTransfer.files;
  listChosen();
});
$('photo').addEventListener('change', listChosen);
$('landmarks').addEventListener('change', listChosen);
$('fit-form').addEventListener('submit', submit);
$('erase').addEventListener('click', erase);

// the limits the deployment states, once a key (if it needs one) is known
async function showLimits() {
  if (document.body.dataset.auth === 'api-key' && !apiKey) return;
  const response = await api('GET', '/v1/info');
  if (!response.ok) return;
  const info = await response.json();
  const l = info.limits;
  $('limits').textContent = `Up to ${Math.round(l.max_upload_bytes / 1048576)} MB and ${l.max_pixels / 1e6} megapixels ` +
    `per photo. Results are kept ${Math.round(info.retention.result_seconds / 3600)} h; the photo is deleted when ` +
    'the fit ends.';
}

if (document.body.dataset.auth === 'api-key') {
  $('key-box').hidden = false;
  $('apikey').value = apiKey;
}
showLimits();
