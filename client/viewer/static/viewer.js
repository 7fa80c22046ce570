// dve view: draws what the viewer process sends over its WebSocket.
//
// Messages: "world" (JSON, once per world: rooms, portals, mesh geometry), "roster" (JSON,
// when the entity list changes: id, marking, category, shape) and binary frames (see
// client/viewer/frames.py: header + float32 blocks whose entity rows follow the roster).
// The page asks for each frame with {"type": "next"} after it has drawn the last one, so a
// slow page makes the viewer drop frames instead of queueing them.
import * as THREE from './three.module.min.js';
import { OrbitControls } from './OrbitControls.js';

const FLASH_S = 0.6;
const MAX_FLASHES = 64;
const FOCUS_STEP = 2.0; // m the camera target moves before the viewer's interest follows
const DOM_PERIOD_MS = 250;
const STAT = { pdus: 1, ageMean: 2, ageMax: 3, groups: 5 }; // columns of the stat block
const COLOURS = {
  static: 0xb0644e, ground: 0x3d4a3c, kinematic: 0x6fa8dc, crate: 0xc8924f, barrel: 0x7d5230,
  hand: 0xf1c7a0, tool: 0xff3ea5, dynamic: 0x9aa0a6, mesh: 0x8e9196,
};
const BALL_COLOURS = [0xe4572e, 0x29c4a9, 0xf3c623, 0x4f8fe6, 0xb86bd8];

const $ = (id) => document.getElementById(id);
const state = {
  world: null, roster: [], rosterVersion: -1, objects: [], rows: new Map(), pending: null,
  pendingRoster: null, hands: [], framed: null,
  frames: 0, dropped: 0, lastSequence: -1, stats: new Float32Array(7), follow: null,
  lastFocus: null, connected: false, play: null, cellsKey: '', lastDom: 0, time: 0,
};

// ------------------------------------------------------------------ renderer and scene
const canvas = $('scene');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1a2230);
scene.fog = new THREE.Fog(0x1a2230, 90, 260);
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 1000);
camera.up.set(0, 0, 1);
camera.position.set(-8, -42, 30);
const controls = new OrbitControls(camera, canvas);
controls.enableDamping = true;
controls.target.set(10, -2, 0);
controls.maxPolarAngle = Math.PI * 0.495;

scene.add(new THREE.HemisphereLight(0xdfeaff, 0x3a3226, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.set(-30, -50, 80);
scene.add(sun);

const ground = new THREE.Mesh(new THREE.PlaneGeometry(600, 600),
  new THREE.MeshLambertMaterial({ color: COLOURS.ground }));
ground.position.z = -0.02;
scene.add(ground);
const grid = new THREE.GridHelper(300, 60, 0x6d7d6a, 0x56654f);
grid.rotation.x = Math.PI / 2;
grid.material.transparent = true;
grid.material.opacity = 0.35;
scene.add(grid);

const worldGroup = new THREE.Group();
const entityGroup = new THREE.Group();
const cellGroup = new THREE.Group();
const focusGroup = new THREE.Group();
scene.add(worldGroup, entityGroup, cellGroup, focusGroup);

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

// ------------------------------------------------------------------ helpers
function label(text, colour = '#ffffff', height = 0.42) {
  const pad = 8, font = 30;
  const c = document.createElement('canvas');
  const ctx = c.getContext('2d');
  ctx.font = `600 ${font}px system-ui, sans-serif`;
  c.width = Math.ceil(ctx.measureText(text).width) + pad * 2;
  c.height = font + pad * 2;
  ctx.font = `600 ${font}px system-ui, sans-serif`;
  ctx.fillStyle = 'rgba(10, 14, 20, 0.62)';
  ctx.fillRect(0, 0, c.width, c.height);
  ctx.fillStyle = colour;
  ctx.textBaseline = 'middle';
  ctx.fillText(text, pad, c.height / 2 + 1);
  const texture = new THREE.CanvasTexture(c);
  texture.colorSpace = THREE.SRGBColorSpace;
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: texture, depthTest: false }));
  sprite.scale.set(height * c.width / c.height, height, 1);
  sprite.renderOrder = 10;
  return sprite;
}

function hashHue(text) {
  let h = 0;
  for (const ch of text) h = (h * 31 + ch.charCodeAt(0)) >>> 0;
  return (h % 360) / 360;
}

function circle(radius, colour, opacity) {
  const points = [];
  for (let i = 0; i <= 96; i++) {
    const a = (i / 96) * Math.PI * 2;
    points.push(new THREE.Vector3(Math.cos(a) * radius, Math.sin(a) * radius, 0));
  }
  return new THREE.Line(new THREE.BufferGeometry().setFromPoints(points),
    new THREE.LineBasicMaterial({ color: colour, transparent: true, opacity }));
}

function dispose(group) {
  group.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) {
      if (o.material.map) o.material.map.dispose();
      o.material.dispose();
    }
  });
  group.clear();
}

// ------------------------------------------------------------------ the static world
function showWorld(world) {
  state.world = world;
  dispose(worldGroup);
  // the note names the world already ("world default matches the server's")
  $('world-name').textContent = world.note || (world.name ? `world “${world.name}”` : '');
  let lo = null, hi = null;
  for (const room of world.rooms) {
    const [x0, y0] = room.min, [x1, y1] = room.max;
    const floor = new THREE.Mesh(new THREE.PlaneGeometry(x1 - x0, y1 - y0),
      new THREE.MeshBasicMaterial({ color: new THREE.Color().setHSL(hashHue(room.name), 0.35, 0.5),
        transparent: true, opacity: 0.16, depthWrite: false }));
    floor.position.set((x0 + x1) / 2, (y0 + y1) / 2, 0.01);
    worldGroup.add(floor);
    const box = new THREE.Box3(new THREE.Vector3(...room.min), new THREE.Vector3(...room.max));
    const edges = new THREE.Box3Helper(box, 0x9fb4c8);
    edges.material.transparent = true;
    edges.material.opacity = room.max[2] - room.min[2] > 5 ? 0.0 : 0.22;
    worldGroup.add(edges);
    const name = label(room.name, '#cfe3f5', 0.55);
    name.position.set((x0 + x1) / 2, (y0 + y1) / 2, Math.min(room.max[2], 4) + 0.6);
    worldGroup.add(name);
    lo = lo ? lo.min(box.min) : box.min.clone();
    hi = hi ? hi.max(box.max) : box.max.clone();
  }
  for (const portal of world.portals) {
    const frame = new THREE.Mesh(new THREE.PlaneGeometry(portal.width, portal.height),
      new THREE.MeshBasicMaterial({ color: 0x5cc8ff, transparent: true, opacity: 0.18,
        side: THREE.DoubleSide, depthWrite: false }));
    frame.position.set(...portal.center);
    frame.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), new THREE.Vector3(...portal.normal));
    frame.rotateZ(Math.abs(portal.normal[0]) > 0.5 ? Math.PI / 2 : 0);
    worldGroup.add(frame);
  }
  const bounds = world.extent || (lo ? [lo.toArray(), hi.toArray()] : null);
  if (bounds) frameBounds(bounds);
  state.cellsKey = '';
}

// The camera looks from the south-west and above; it stands back until the sphere around the
// world's bounds fits inside the narrower of the two fields of view.
const VIEW_DIRECTION = new THREE.Vector3(-0.12, -0.62, 0.78).normalize();
function frameBounds([a, b]) {
  const box = new THREE.Box3(new THREE.Vector3(...a), new THREE.Vector3(...b));
  const centre = box.getCenter(new THREE.Vector3());
  const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 5);
  const vertical = THREE.MathUtils.degToRad(camera.fov) / 2;
  const horizontal = Math.atan(Math.tan(vertical) * camera.aspect);
  const distance = radius / Math.sin(Math.min(vertical, horizontal));
  controls.target.copy(centre);
  camera.position.copy(centre).addScaledVector(VIEW_DIRECTION, distance);
  camera.far = Math.max(1000, 4 * distance);
  camera.updateProjectionMatrix();
  controls.update();
  state.framed = [a, b];
}

// ------------------------------------------------------------------ entities
const geometries = new Map();
function geometryFor(shape) {
  const key = JSON.stringify(shape);
  if (geometries.has(key)) return geometries.get(key);
  let g = null;
  if (shape.type === 'box') {
    const [x, y, z] = shape.half_extents;
    g = new THREE.BoxGeometry(2 * x, 2 * y, 2 * z);
  } else if (shape.type === 'sphere') {
    g = new THREE.SphereGeometry(shape.radius, 24, 16);
  } else if (shape.type === 'capsule') {
    g = new THREE.CapsuleGeometry(shape.radius, 2 * shape.half_length, 6, 16);
    g.rotateX(Math.PI / 2); // three's capsules run along y, dve's along local z
  } else if (shape.type === 'mesh' && state.world && state.world.meshes[shape.mesh]) {
    const mesh = state.world.meshes[shape.mesh];
    g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.Float32BufferAttribute(mesh.vertices, 3));
    g.setIndex(mesh.faces);
    g.computeVertexNormals();
  }
  geometries.set(key, g);
  return g;
}

function material(colour, extra = {}) {
  return new THREE.MeshStandardMaterial({ color: colour, roughness: 0.75, metalness: 0.05, ...extra });
}

function makeAvatar(entity) {
  const group = new THREE.Group();
  const hue = hashHue(entity.marking || entity.id);
  const body = material(new THREE.Color().setHSL(hue, 0.6, 0.55));
  group.add(new THREE.Mesh(geometryFor(entity.shape), body));
  // the head turns about the neck, on top of the upright body (see splitAvatarPose)
  const neck = new THREE.Group();
  neck.position.z = entity.shape.half_length + entity.shape.radius;
  const head = new THREE.Mesh(new THREE.SphereGeometry(0.2, 20, 14), material(0xf1c7a0));
  head.position.z = 0.16;
  const visor = new THREE.Mesh(new THREE.BoxGeometry(0.08, 0.26, 0.09), material(0x1b2530, { roughness: 0.2 }));
  visor.position.set(0.17, 0, 0.2); // facing local +x
  neck.add(head, visor);
  group.add(neck);
  group.userData.head = neck;
  return group;
}

function makeStylus(radius) {
  // the device's pen above its tip, so a 5 cm tool can be found in a room
  const pen = new THREE.Mesh(new THREE.CylinderGeometry(radius * 0.25, radius * 0.4, 0.24, 10),
    material(0x30343c, { roughness: 0.4 }));
  pen.rotation.x = Math.PI / 2;
  pen.position.z = radius + 0.12;
  return pen;
}

function makeEntity(entity) {
  let object;
  const geometry = entity.category === 'ground' ? null : geometryFor(entity.shape);
  if (entity.category === 'avatar') {
    object = makeAvatar(entity);
  } else if (!geometry) {
    object = new THREE.Group();
  } else {
    let colour = COLOURS[entity.category] ?? COLOURS.dynamic;
    if (entity.category === 'ball') colour = BALL_COLOURS[Number(entity.id.split(':')[2]) % BALL_COLOURS.length];
    if (entity.shape.type === 'mesh') colour = COLOURS.mesh;
    const extra = entity.category === 'tool' ? { emissive: 0x551133 } : {};
    object = new THREE.Mesh(geometry, material(colour, extra));
    if (entity.category === 'tool') object.add(makeStylus(entity.shape.radius));
  }
  if (entity.category === 'tool') {
    const arrow = new THREE.ArrowHelper(new THREE.Vector3(0, 0, 1), new THREE.Vector3(), 0.4, 0xffe14d, 0.12, 0.07);
    arrow.visible = false;
    object.userData.arrow = arrow;
    entityGroup.add(arrow);
  }
  const named = ['avatar', 'tool'].includes(entity.category);
  if (entity.marking && entity.category !== 'static' && entity.category !== 'ground') {
    const tag = label(entity.name || entity.marking, named ? '#ffffff' : '#d6dde6', named ? 0.34 : 0.22);
    const height = entity.shape.half_length !== undefined
      ? entity.shape.half_length + entity.shape.radius + 0.75
      : (entity.shape.radius ?? (entity.shape.half_extents ? entity.shape.half_extents[2] : 0.3)) + 0.3;
    tag.position.z = height;
    tag.visible = named;
    tag.userData.always = named;
    object.userData.tag = tag;
    object.add(tag);
  }
  object.userData.entity = entity;
  return object;
}

const handLines = new THREE.LineSegments(new THREE.BufferGeometry(),
  new THREE.LineBasicMaterial({ color: 0xf1c7a0, transparent: true, opacity: 0.8 }));
scene.add(handLines);

function showRoster(message) {
  for (const object of state.objects) {
    if (object.userData.arrow) entityGroup.remove(object.userData.arrow);
  }
  entityGroup.clear();
  state.roster = message.entities;
  state.rosterVersion = message.version;
  state.objects = state.roster.map(makeEntity);
  state.rows = new Map(state.roster.map((e, i) => [e.id, i]));
  for (const object of state.objects) entityGroup.add(object);
  const avatars = new Map();
  state.roster.forEach((e, i) => { if (e.category === 'avatar') avatars.set(e.marking.slice(0, 6), i); });
  state.hands = [];
  state.roster.forEach((e, i) => {
    if (e.category !== 'hand') return;
    const owner = avatars.get(e.marking.replace(/-hand\d?$/, ''));
    if (owner !== undefined) state.hands.push([owner, i]);
  });
  handLines.geometry.dispose();
  handLines.geometry = new THREE.BufferGeometry();
  handLines.geometry.setAttribute('position', new THREE.Float32BufferAttribute(new Float32Array(state.hands.length * 6), 3));
  applyLabels();
  renderList();
}

function applyLabels() {
  const all = $('all-labels').checked;
  state.objects.forEach((object, i) => {
    const tag = object.userData.tag;
    if (tag) tag.visible = all || tag.userData.always || state.follow === state.roster[i].id;
  });
}

function renderList() {
  const list = $('entity-list');
  const filter = $('filter').value.trim().toLowerCase();
  const items = [];
  state.roster.forEach((entity) => {
    const text = `${entity.name} ${entity.marking} ${entity.id} ${entity.category}`.toLowerCase();
    if (filter && !text.includes(filter)) return;
    const li = document.createElement('li');
    li.dataset.id = entity.id;
    if (state.follow === entity.id) li.classList.add('followed');
    const swatch = document.createElement('span');
    swatch.className = 'swatch';
    const colour = entity.category === 'avatar'
      ? new THREE.Color().setHSL(hashHue(entity.marking || entity.id), 0.6, 0.55)
      : new THREE.Color(entity.category === 'ball' ? BALL_COLOURS[Number(entity.id.split(':')[2]) % BALL_COLOURS.length]
        : COLOURS[entity.category] ?? COLOURS.dynamic);
    swatch.style.background = `#${colour.getHexString()}`;
    const name = document.createElement('span');
    name.className = 'name';
    // the world file's full name (the 11-character marking cuts it); CSS adds an ellipsis
    // only where the panel is too narrow, and the full name shows on hover
    name.textContent = entity.name || entity.marking || `(${entity.category})`;
    li.title = `${name.textContent} (${entity.id} · ${entity.category})`;
    const id = document.createElement('span');
    id.className = 'id';
    id.textContent = `${entity.id} · ${entity.category}`;
    li.append(swatch, name, id);
    items.push(li);
  });
  list.replaceChildren(...items);
}

$('entity-list').addEventListener('click', (event) => {
  const li = event.target.closest('li');
  if (li) follow(li.dataset.id);
});
$('filter').addEventListener('input', renderList);
$('all-labels').addEventListener('change', applyLabels);
$('unfollow').addEventListener('click', () => follow(null));

function follow(id) {
  state.follow = id && state.rows.has(id) ? id : null;
  const entity = state.follow ? state.roster[state.rows.get(state.follow)] : null;
  $('follow-name').textContent = entity ? (entity.marking || entity.id) : 'nothing';
  $('unfollow').disabled = !entity;
  applyLabels();
  renderList();
}

// ------------------------------------------------------------------ interest cells, aura, focus
function showCells(cells, cellSize) {
  let key = `${cellSize}`;
  for (let i = 0; i < cells.length; i++) key += `,${cells[i]}`;
  if (key === state.cellsKey) return;
  state.cellsKey = key;
  dispose(cellGroup);
  const fill = new THREE.MeshBasicMaterial({ color: 0x5cc8ff, transparent: true, opacity: 0.05, depthWrite: false });
  const edge = new THREE.LineBasicMaterial({ color: 0x5cc8ff, transparent: true, opacity: 0.3 });
  const quad = new THREE.PlaneGeometry(cellSize, cellSize);
  const outline = new THREE.EdgesGeometry(quad);
  for (let i = 0; i + 1 < cells.length; i += 2) {
    const x = (cells[i] + 0.5) * cellSize, y = (cells[i + 1] + 0.5) * cellSize;
    const tile = new THREE.Mesh(quad, fill);
    tile.position.set(x, y, 0.005);
    const line = new THREE.LineSegments(outline, edge);
    line.position.set(x, y, 0.03);
    cellGroup.add(tile, line);
  }
}

let focusKey = '';
function showFocus(block) {
  const [x, y, , aura, reach] = block;
  const key = `${aura},${reach}`;
  if (key !== focusKey) {
    focusKey = key;
    dispose(focusGroup);
    focusGroup.add(circle(aura, 0xffe14d, 0.55), circle(reach, 0xffe14d, 0.25));
  }
  focusGroup.position.set(x, y, 0.04);
}

// ------------------------------------------------------------------ collision flashes
const flashes = [];
const flashGeometry = new THREE.SphereGeometry(1, 16, 12);
for (let i = 0; i < MAX_FLASHES; i++) {
  const flash = new THREE.Mesh(flashGeometry, new THREE.MeshBasicMaterial({
    color: 0xfff1a8, transparent: true, opacity: 0, depthWrite: false, blending: THREE.AdditiveBlending }));
  flash.visible = false;
  flashes.push(flash);
  scene.add(flash);
}
function showFlashes(block, rows) {
  const first = Math.max(0, rows - MAX_FLASHES); // rows run oldest to newest: show the newest
  for (let i = 0; i < MAX_FLASHES; i++) {
    const flash = flashes[i];
    if (first + i >= rows) { flash.visible = false; continue; }
    const o = (first + i) * 5, age = block[o + 3], strength = block[o + 4];
    const fade = Math.max(0, 1 - age / FLASH_S);
    flash.visible = fade > 0;
    flash.position.set(block[o], block[o + 1], block[o + 2]);
    flash.scale.setScalar((0.08 + Math.min(strength, 4) * 0.04) * (1 + 1.5 * (1 - fade)));
    flash.material.opacity = 0.7 * fade;
  }
}

// ------------------------------------------------------------------ frames
function readFrame(buffer) {
  const view = new DataView(buffer);
  const magic = String.fromCharCode(view.getUint8(0), view.getUint8(1), view.getUint8(2), view.getUint8(3));
  if (magic !== 'DVEF') throw new Error(`not a viewer frame: ${magic}`);
  const frame = { sequence: view.getUint32(4, true), time: view.getFloat64(8, true),
    roster: view.getUint32(16, true), blocks: {} };
  let offset = 24;
  const count = view.getUint32(20, true);
  for (let b = 0; b < count; b++) {
    const tag = String.fromCharCode(...new Uint8Array(buffer, offset, 4));
    const rows = view.getUint32(offset + 4, true), columns = view.getUint32(offset + 8, true);
    offset += 12;
    frame.blocks[tag] = { rows, columns, data: new Float32Array(buffer, offset, rows * columns) };
    offset += rows * columns * 4;
  }
  return frame;
}

const _q = new THREE.Quaternion();
const _v = new THREE.Vector3();
const _pose = new THREE.Quaternion();
const _forward = new THREE.Vector3();
const UP = new THREE.Vector3(0, 0, 1);
const _nod = new THREE.Euler(0, 0, 0, 'ZYX');
const _nodQ = new THREE.Quaternion();

// An avatar stands: its body takes only the heading of the pose it is sent (where its +x
// points on the ground) and its head the rest, a nod or a tilt. dve's server sends upright
// avatars already (it drives the body by the head sensor's heading and sends the nod as the
// head's articulated part, the frame's "head" block); this keeps a pose from
// elsewhere (another DIS source, a recording from an older server) from laying one down.
function splitAvatarPose(pose, body, head) {
  _forward.set(1, 0, 0).applyQuaternion(pose);
  if (Math.hypot(_forward.x, _forward.y) < 1e-6) {
    // looking straight down (up): the crown points ahead (back)
    const down = _forward.z < 0;
    _forward.set(0, 0, 1).applyQuaternion(pose);
    if (!down) _forward.negate();
  }
  body.setFromAxisAngle(UP, Math.atan2(_forward.y, _forward.x));
  head.copy(body).invert().multiply(pose);
}
function applyFrame(frame) {
  if (state.lastSequence >= 0 && frame.sequence > state.lastSequence + 1) {
    state.dropped += frame.sequence - state.lastSequence - 1;
  }
  state.lastSequence = frame.sequence;
  state.frames += 1;
  state.time = frame.time;
  const b = frame.blocks;
  state.stats = b['stat'].data;
  if (b['play']) state.play = b['play'].data;
  if (b['focs']) showFocus(b['focs'].data);
  if (b['cell'] && state.world) showCells(b['cell'].data, state.world.cell_size);
  showFlashes(b['hits'].data, b['hits'].rows);
  const pos = b['pos '], rot = b['rot '], nods = b['head'];
  state.frameRoster = frame.roster;
  if (frame.roster !== state.rosterVersion || pos.rows !== state.objects.length) return;
  for (let i = 0; i < pos.rows; i++) {
    const object = state.objects[i];
    object.position.set(pos.data[3 * i], pos.data[3 * i + 1], pos.data[3 * i + 2]);
    const head = object.userData.head;
    const pose = head ? _pose : object.quaternion;
    pose.set(rot.data[4 * i], rot.data[4 * i + 1], rot.data[4 * i + 2], rot.data[4 * i + 3]);
    if (head) {
      splitAvatarPose(pose, object.quaternion, head.quaternion);
      // the head's articulated part (DIS elevation and rotation): pitch about the body's y,
      // roll about its x, on top of whatever tilt the pose itself brought
      if (nods) {
        _nod.set(nods.data[2 * i + 1], nods.data[2 * i], 0);
        head.quaternion.multiply(_nodQ.setFromEuler(_nod));
      }
    }
    if (object.userData.arrow) object.userData.arrow.visible = false;
  }
  const tool = b['tool'];
  for (let t = 0; t < tool.rows; t++) {
    const o = t * 5, object = state.objects[tool.data[o]];
    const arrow = object && object.userData.arrow;
    if (!arrow) continue;
    arrow.position.copy(object.position);
    arrow.setDirection(_v.set(tool.data[o + 1], tool.data[o + 2], tool.data[o + 3]));
    arrow.setLength(0.3, 0.1, 0.06);
    arrow.visible = true;
  }
  const lines = handLines.geometry.getAttribute('position');
  state.hands.forEach(([owner, hand], k) => {
    const a = state.objects[owner].position, h = state.objects[hand].position;
    const shoulder = _v.set(0, 0, 0.35).applyQuaternion(_q.copy(state.objects[owner].quaternion)).add(a);
    lines.setXYZ(2 * k, shoulder.x, shoulder.y, shoulder.z);
    lines.setXYZ(2 * k + 1, h.x, h.y, h.z);
  });
  lines.needsUpdate = true;
}

function followCamera() {
  if (!state.follow) return;
  const row = state.rows.get(state.follow);
  if (row === undefined) { follow(null); return; }
  const target = state.objects[row].position;
  _v.subVectors(target, controls.target).multiplyScalar(0.25);
  controls.target.add(_v);
  camera.position.add(_v);
}

function sendFocus() {
  const t = controls.target;
  if (!state.lastFocus || state.lastFocus.distanceTo(t) > FOCUS_STEP) {
    state.lastFocus = t.clone();
    send({ type: 'focus', position: [t.x, t.y, 0] });
  }
}

function updateDom(now) {
  if (now - state.lastDom < DOM_PERIOD_MS) return;
  state.lastDom = now;
  const s = state.stats;
  $('entity-count').textContent = `${state.roster.length}`;
  $('pdu-rate').textContent = s[STAT.pdus].toFixed(0);
  $('update-age').textContent = `${s[STAT.ageMean].toFixed(2)} / ${s[STAT.ageMax].toFixed(1)} s`;
  $('frame-count').textContent = `${state.frames}`;
  $('frames-dropped').textContent = `${state.dropped}`;
  $('group-count').textContent = s[STAT.groups].toFixed(0);
  if (state.play) showReplay(state.play);
}

// ------------------------------------------------------------------ replay controls
let seeking = false;
function showReplay([position, duration, paused, speed]) {
  $('replay').hidden = false;
  if (state.connected) $('connection').textContent = paused ? 'replay · paused' : 'replay';
  const timeline = $('timeline');
  timeline.max = `${duration}`;
  if (!seeking) timeline.value = `${position}`;
  $('play-pause').textContent = paused ? 'play' : 'pause';
  $('replay-time').textContent = `${position.toFixed(1)} / ${duration.toFixed(1)} s`;
  if (document.activeElement !== $('speed')) $('speed').value = `${speed}`;
}
$('timeline').addEventListener('input', () => { seeking = true; });
$('timeline').addEventListener('change', () => {
  seeking = false;
  send({ type: 'seek', seconds: Number($('timeline').value) });
});
$('play-pause').addEventListener('click', () => {
  send({ type: state.play && state.play[2] ? 'resume' : 'pause' });
});
$('speed').addEventListener('change', () => send({ type: 'speed', factor: Number($('speed').value) }));

// ------------------------------------------------------------------ connection
let socket = null;
function send(message) {
  if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(message));
}

function connect() {
  socket = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`);
  socket.binaryType = 'arraybuffer';
  socket.onopen = () => {
    state.connected = true;
    state.lastFocus = null;
    $('connection').textContent = 'live';
    $('connection').className = 'state-up';
  };
  socket.onmessage = (event) => {
    if (typeof event.data === 'string') {
      const message = JSON.parse(event.data);
      if (message.type === 'world') showWorld(message);
      else if (message.type === 'roster') state.pendingRoster = message; // drawn with its frame
      else if (message.type === 'error') console.warn('viewer:', message.message);
      return;
    }
    state.pending = readFrame(event.data);
  };
  socket.onclose = () => {
    state.connected = false;
    $('connection').textContent = 'disconnected';
    $('connection').className = 'state-down';
    setTimeout(connect, 2000);
  };
}

function animate(now) {
  requestAnimationFrame(animate);
  if (state.pending) {
    // a new roster's objects appear with the first frame that places them, never at the origin
    if (state.pendingRoster && state.pending.roster === state.pendingRoster.version) {
      showRoster(state.pendingRoster);
      state.pendingRoster = null;
    }
    applyFrame(state.pending);
    state.pending = null;
    send({ type: 'next' });
  }
  followCamera();
  controls.update();
  sendFocus();
  updateDom(now);
  renderer.render(scene, camera);
}

// ------------------------------------------------------------------ for tests and scripts
window.dveViewer = {
  get entityCount() { return state.roster.length; },
  get frames() { return state.frames; },
  get rosterVersion() { return state.rosterVersion; },
  get frameRoster() { return state.frameRoster; },
  get dropped() { return state.dropped; },
  get connected() { return state.connected; },
  get worldName() { return state.world ? state.world.name : null; },
  get time() { return state.time; },
  // whether every corner of the world's bounds is on screen (the default camera frames them)
  boundsInView() {
    if (!state.framed) return false;
    const [a, b] = state.framed;
    camera.updateMatrixWorld();
    for (const x of [a[0], b[0]]) for (const y of [a[1], b[1]]) for (const z of [a[2], b[2]]) {
      const p = _v.set(x, y, z).project(camera);
      if (Math.abs(p.x) > 1 || Math.abs(p.y) > 1) return false;
    }
    return true;
  },
  get replay() {
    return state.play ? { position: state.play[0], duration: state.play[1],
      paused: Boolean(state.play[2]), speed: state.play[3] } : null;
  },
  entityPositions() {
    const out = {};
    state.roster.forEach((entity, i) => {
      const object = state.objects[i], p = object.position;
      const up = _v.set(0, 0, 1).applyQuaternion(object.quaternion);
      out[entity.id] = { marking: entity.marking, name: entity.name, category: entity.category,
        position: [p.x, p.y, p.z], up: [up.x, up.y, up.z] };
      const head = object.userData.head;
      if (head) out[entity.id].head = head.quaternion.toArray();
    });
    return out;
  },
  // the body's and the head's quaternion (x, y, z, w) for an avatar sent the pose `q`
  splitAvatarPose(q) {
    const body = new THREE.Quaternion(), head = new THREE.Quaternion();
    splitAvatarPose(new THREE.Quaternion(...q), body, head);
    return { body: body.toArray(), head: head.toArray() };
  },
  follow,
  seek: (seconds) => send({ type: 'seek', seconds }),
  pause: () => send({ type: 'pause' }),
  resume: () => send({ type: 'resume' }),
  setSpeed: (factor) => send({ type: 'speed', factor }),
};

connect();
requestAnimationFrame(animate);
