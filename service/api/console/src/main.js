// The operator console: a map picker, then one map's 3D view, timeline, text query, object detail, Cypher box
// and live panel. Every call goes to the API that served the page; the page only ever reads.
import { api, apiImage, ApiError, apiKey, enc, setApiKey } from "./api.js";
import { CHANGE_COLORS, PREDICATE_COLORS, instanceColor, turbo } from "./colors.js";
import { MapView } from "./view.js";

const POLL_MS = 1000;
const HITS = 10;
const CHIPS = 40;
const DEFAULT_CYPHER =
  "MATCH (o:Object {map_id: $map_id}) WHERE o.retired_frame IS NULL\n" +
  "RETURN o.id AS id, o.n_obs AS observations, o.first_frame AS first_frame\n" +
  "ORDER BY observations DESC LIMIT 10";

const $ = (id) => document.getElementById(id);
const state = {
  mapId: null,
  frames: [],
  pos: -1,
  status: null,
  heatText: "",
  selected: null,
  sceneSeq: 0,
  polling: false,
  playing: null,
};
let view = null;

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "style") e.style.cssText = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children.flat()) if (c !== null && c !== undefined) e.append(c);
  return e;
}

// Ids of the open map are shown without their map prefix ("O12"); the full id is the tooltip.
function shortId(id) {
  return state.mapId && id.startsWith(`${state.mapId}:`) ? id.slice(state.mapId.length + 1) : id;
}

function idLink(id) {
  return el("span", { class: "id", "data-object": id, title: id, onclick: () => selectObject(id) }, shortId(id));
}

function toast(message) {
  const t = $("toast");
  t.textContent = message;
  t.hidden = false;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => (t.hidden = true), 6000);
}

function failed(err) {
  if (err instanceof ApiError && err.status === 401) {
    $("key-form").classList.add("needed");
    toast(`${err.message}\nEnter an API key with the read role above.`);
  } else {
    toast(err instanceof ApiError ? `${err.kind || "Error"}: ${err.message}` : String(err));
  }
}

function fmt(v, digits = 2) {
  return v === null || v === undefined ? "–" : Number(v).toFixed(digits);
}

// ------------------------------------------------------------------ maps

async function loadMaps() {
  const { maps } = await api("/maps");
  const select = $("map-select");
  select.replaceChildren(el("option", { value: "" }, "all maps…"));
  for (const m of maps) select.append(el("option", { value: m.map_id }, m.map_id));
  select.value = state.mapId || "";
  const body = $("map-table").querySelector("tbody");
  body.replaceChildren(
    ...maps.map((m) =>
      el(
        "tr",
        {},
        el("td", {}, el("a", { href: `/console?map=${enc(m.map_id)}` }, m.map_id)),
        el("td", {}, m.name || ""),
        el("td", {}, m.last_frame ?? "–"),
        el("td", {}, m.n_objects ?? "–"),
        el("td", {}, m.encoder || ""),
      ),
    ),
  );
}

// ------------------------------------------------------------------ timeline

function atEnd() {
  return state.pos === state.frames.length - 1;
}

function setTimelineRange() {
  const t = $("timeline");
  t.max = String(Math.max(0, state.frames.length - 1));
  t.disabled = state.frames.length === 0;
}

async function showPosition(pos) {
  if (!state.frames.length) return;
  state.pos = Math.max(0, Math.min(pos, state.frames.length - 1));
  $("timeline").value = String(state.pos);
  const frame = state.frames[state.pos];
  const last = state.frames[state.frames.length - 1].frame_idx;
  $("frame-label").textContent = `frame ${frame.frame_idx} of ${last}${atEnd() ? " (now)" : ""}` +
    (frame.t !== null && frame.t !== undefined ? ` · t ${fmt(frame.t)} s` : "");
  const seq = ++state.sceneSeq;
  const asOf = atEnd() ? null : frame.frame_idx;
  const [scene, changes] = await Promise.all([
    api(`/maps/${enc(state.mapId)}/scene${asOf === null ? "" : `?as_of=${asOf}`}`),
    api(`/maps/${enc(state.mapId)}/frames/${frame.frame_idx}/changes`),
  ]);
  if (seq !== state.sceneSeq) return; // a later position was asked for meanwhile
  view.setScene(scene);
  view.setTrajectory(state.frames, frame.frame_idx);
  showChanges(changes);
  if (state.heatText) await runTextQuery(state.heatText);
  if (state.selected) view.select(state.selected);
  updateHud(scene);
  document.body.dataset.frame = String(frame.frame_idx);
}

function showChanges(c) {
  const merged = new Set(c.merged.flatMap((m) => [m.absorbed, m.into]));
  const highlight = { created: new Set(c.created), updated: new Set(c.updated), merged };
  view.setHighlight($("highlight").checked ? highlight : null);
  state.highlight = highlight;
  const groups = [
    ["created", "created", c.created.map((id) => idLink(id))],
    ["updated", "updated", c.updated.map((id) => idLink(id))],
    ["merged", "merged", c.merged.map((m) => el("span", {}, idLink(m.absorbed), " → ", idLink(m.into)))],
    [
      "predicates_added",
      "relations added",
      c.predicates_added.map((p) => el("span", {}, idLink(p.subject), ` ${p.predicate.toLowerCase()} `, idLink(p.object))),
    ],
    [
      "predicates_retired",
      "relations retired",
      c.predicates_retired.map((p) => el("span", {}, idLink(p.subject), ` ${p.predicate.toLowerCase()} `, idLink(p.object))),
    ],
  ];
  const box = $("changes");
  box.replaceChildren();
  for (const [key, title, items] of groups) {
    if (!items.length) continue;
    const more = items.length > CHIPS ? el("span", { class: "hint" }, ` +${items.length - CHIPS} more`) : null;
    const chips = items.slice(0, CHIPS).flatMap((x, i) => (i ? [", ", x] : [x]));
    box.append(el("div", { class: `group ${key}`, "data-change": key }, el("b", {}, `${title} ${items.length}`), " ", ...chips, more));
  }
  if (!box.children.length) box.append(el("span", { class: "none" }, `frame ${c.frame_idx} changed nothing`));
}

function updateHud(scene) {
  const drawn = scene.objects.reduce((a, o) => a + o.n_points, 0);
  const thinned = drawn < scene.n_voxels ? ` (thinned from ${scene.n_voxels.toLocaleString()} cells)` : "";
  const fps = view.fps ? `\n${view.fps.toFixed(1)} fps` : "";
  $("hud").textContent =
    `${scene.objects.length.toLocaleString()} objects · ${drawn.toLocaleString()} points${thinned}` +
    ` · ${scene.predicates.length} relations${fps}`;
  state.scene = scene;
}

function legend() {
  const items = Object.entries(CHANGE_COLORS)
    .filter(([k]) => k !== "selected")
    .map(([k, c]) => el("span", { style: `--c:${c}` }, k));
  const rel = Object.entries(PREDICATE_COLORS).map(([k, c]) => el("span", { style: `--c:${c}` }, k.toLowerCase().replace("_", " ")));
  $("legend").replaceChildren(...items, ...rel);
}

// ------------------------------------------------------------------ text query

async function runTextQuery(text) {
  const asOf = atEnd() ? null : state.frames[state.pos].frame_idx;
  const res = await api(`/maps/${enc(state.mapId)}/query/similarity`, { method: "POST", body: { text, as_of: asOf } });
  state.heatText = text;
  const scores = new Map(res.scores.map((s) => [s.id, s.score]));
  view.setHeat(scores);
  const [lo, hi] = view.heatRange || [0, 1];
  $("heat-legend").hidden = false;
  $("heat-min").textContent = fmt(lo);
  $("heat-max").textContent = fmt(hi);
  const hits = res.scores.slice(0, HITS);
  $("hits").replaceChildren(
    ...hits.map((h) => {
      const swatch = turbo(hi > lo ? (h.score - lo) / (hi - lo) : 1).getStyle();
      const thumb = el("div", { class: "nothumb" });
      loadThumb(h.id, thumb, "");
      return el(
        "li",
        { "data-object": h.id, onclick: () => selectObject(h.id) },
        thumb,
        el("div", {}, el("span", { class: "swatch", style: `background:${swatch}` }), el("span", { class: "id", title: h.id }, shortId(h.id)),
          el("div", { class: "bar", style: `width:${Math.max(4, ((h.score - lo) / (hi - lo || 1)) * 100)}%;background:${swatch}` })),
        el("span", {}, fmt(h.score, 3)),
      );
    }),
  );
}

// Only objects the worker kept a view of have a thumbnail (asking for the others would be a 404).
async function loadThumb(id, holder, cls) {
  const i = view.index.get(id);
  if (i === undefined || !view.objects[i].has_thumbnail) return;
  const url = await apiImage(`/objects/${enc(id)}/thumbnail.jpg`).catch(() => null);
  if (!url) return;
  const img = el("img", { src: url, alt: `best view of ${id}`, class: cls, "data-thumbnail": id });
  holder.replaceWith(img);
}

function clearTextQuery() {
  state.heatText = "";
  view.setHeat(null);
  $("hits").replaceChildren();
  $("heat-legend").hidden = true;
}

// ------------------------------------------------------------------ object detail

async function selectObject(id) {
  state.selected = id;
  view.select(id);
  const panel = $("detail");
  if (!id) {
    panel.replaceChildren(el("h2", {}, "Object"), el("p", { class: "empty" }, "Click an object in the view, a hit or an id."));
    return;
  }
  const [o, lin] = await Promise.all([api(`/objects/${enc(id)}`), api(`/objects/${enc(id)}/lineage`)]);
  if (state.selected !== id) return;
  const g = o.geometry;
  const color = view.objectColor(id) || instanceColor(id);
  const thumb = el("div", { class: "nothumb" });
  panel.replaceChildren(
    el("h2", {}, "Object"),
    el("div", {}, el("span", { class: "swatch", style: `background:${color.getStyle()}` }), el("b", { "data-testid": "detail-id" }, o.id)),
    thumb,
    el(
      "dl",
      {},
      el("dt", {}, "frames"),
      el("dd", {}, `${o.first_frame} – ${o.last_frame}${o.retired_frame !== null ? ` (merged away in ${o.retired_frame})` : ""}`),
      el("dt", {}, "observations"),
      el("dd", {}, String(o.n_obs)),
      el("dt", {}, "centroid"),
      el("dd", {}, (g.centroid || []).map((v) => fmt(v)).join(", ") + " m"),
      el("dt", {}, "extent"),
      el("dd", {}, (g.extent || []).map((v) => fmt(v)).join(" × ") + " m"),
      el("dt", {}, "voxels"),
      el("dd", {}, `${g.n_voxels} × ${fmt((g.voxel_size || 0) * 100, 1)} cm`),
      el("dt", {}, "encoder"),
      el("dd", {}, `${o.features.encoder || "–"} (${o.features.embedding_dim || "–"}-d)`),
    ),
    el("h3", {}, `relations (${o.relations.length})`),
    relationsTable(o.relations),
    el("h3", {}, `lineage: ${lin.observations.length} observations`),
    observationBars(lin),
    lineageList(o, lin),
  );
  loadThumb(id, thumb, "thumb");
}

function relationsTable(relations) {
  if (!relations.length) return el("p", { class: "hint" }, "none");
  const rows = relations.map((r) =>
    el(
      "tr",
      { class: r.retired_frame !== null ? "retired" : "" },
      el("td", {}, r.direction === "out" ? `${r.predicate.toLowerCase()} →` : `← ${r.predicate.toLowerCase()}`),
      el("td", {}, idLink(r.other)),
      el("td", {}, fmt(r.score)),
      el("td", {}, `${r.first_frame}–${r.retired_frame !== null ? `retired ${r.retired_frame}` : r.last_frame}`),
    ),
  );
  return el("table", { class: "rows" }, el("tr", {}, el("th", {}, "predicate"), el("th", {}, "object"), el("th", {}, "score"), el("th", {}, "frames")), ...rows);
}

function observationBars(lin) {
  const per = new Map();
  for (const ob of lin.observations) per.set(ob.frame_idx, (per.get(ob.frame_idx) || 0) + 1);
  if (!per.size) return el("p", { class: "hint" }, "no observations");
  const lo = Math.min(...per.keys());
  const hi = Math.max(...per.keys());
  const top = Math.max(...per.values());
  const bars = [];
  for (let f = lo; f <= hi && bars.length < 400; f++) {
    const n = per.get(f) || 0;
    bars.push(el("i", { title: `frame ${f}: ${n}`, style: `height:${(n / top) * 100}%;opacity:${n ? 1 : 0.15}` }));
  }
  return el("div", {}, el("div", { class: "obs" }, ...bars), el("div", { class: "hint" }, `frames ${lo} – ${hi}`));
}

function lineageList(o, lin) {
  const items = lin.absorbed.map((m) => el("li", {}, `frame ${m.frame}: `, idLink(m.absorbed), " merged into ", idLink(m.into)));
  if (lin.merged_into) items.push(el("li", {}, `frame ${lin.merged_into.frame}: merged into `, idLink(lin.merged_into.into)));
  const via = [...new Set(lin.observations.map((x) => x.via))].filter((v) => v !== o.id);
  if (via.length) items.push(el("li", {}, "observed as ", ...via.flatMap((v, i) => (i ? [", ", idLink(v)] : [idLink(v)]))));
  return items.length ? el("ul", {}, ...items) : el("p", { class: "hint" }, "nothing merged into it");
}

// ------------------------------------------------------------------ Cypher

async function runCypher() {
  const out = $("cypher-result");
  out.replaceChildren(el("span", { class: "hint" }, "running…"));
  try {
    const res = await api("/cypher", { method: "POST", body: { query: $("cypher").value, params: { map_id: state.mapId } } });
    const head = el("tr", {}, ...res.columns.map((c) => el("th", {}, c)));
    const rows = res.rows.map((r) => el("tr", {}, ...r.map((v) => cell(v))));
    out.replaceChildren(
      el("div", { class: "hint" }, `${res.rows.length} rows${res.truncated ? ` (cut at ${res.row_limit})` : ""}`),
      el("table", { class: "rows", "data-testid": "cypher-table" }, head, ...rows),
    );
  } catch (err) {
    out.replaceChildren(el("div", { class: "error" }, err.message));
  }
}

function cell(v) {
  if (typeof v === "string" && v.startsWith(`${state.mapId}:O`)) {
    return el("td", {}, el("span", { class: "id", "data-object": v, onclick: () => selectObject(v) }, v));
  }
  return el("td", {}, typeof v === "object" && v !== null ? JSON.stringify(v) : String(v));
}

async function loadSchema() {
  const s = await api("/schema?full=true");
  const body = $("schema-body");
  body.replaceChildren(
    el("h3", {}, "labels"),
    ...s.labels.map((l) => el("div", {}, el("b", {}, `:${l.label}`), " ", el("span", { class: "hint" }, l.properties.map((p) => p.name).join(", ")))),
    el("h3", {}, "relationship types"),
    el("div", {}, s.relationship_types.map((r) => r.type).join(", ")),
    el("h3", {}, "examples (click to use)"),
    ...s.examples.map((x) =>
      el("div", { class: "example", title: x.query, onclick: () => ($("cypher").value = x.query) }, `${x.name}: `, el("span", { class: "hint" }, x.description)),
    ),
  );
}

// ------------------------------------------------------------------ live worker

async function poll() {
  if (state.polling) return;
  state.polling = true;
  try {
    const s = await api(`/maps/${enc(state.mapId)}/status`);
    state.status = s;
    $("live-frame").textContent = s.last_frame ?? "–";
    $("live-fps").textContent = s.frames_per_s !== null && s.lease_owner ? fmt(s.frames_per_s, 2) : "–";
    $("live-owner").textContent = s.lease_owner || "none";
    $("live-objects").textContent = String(s.n_objects);
    $("live").classList.toggle("writing", !!s.lease_owner);
    const known = state.frames.length ? state.frames[state.frames.length - 1].frame_idx : -1;
    if (s.last_frame !== null && s.last_frame > known) {
      const { frames } = await api(`/maps/${enc(state.mapId)}/frames?since=${known}`);
      const wasAtEnd = atEnd() || state.pos < 0;
      state.frames.push(...frames);
      setTimelineRange();
      if ($("follow").checked && wasAtEnd && !state.playing) await showPosition(state.frames.length - 1);
      else $("timeline").value = String(state.pos);
    }
  } catch (err) {
    failed(err);
  } finally {
    state.polling = false;
  }
}

function play() {
  if (state.playing) {
    clearInterval(state.playing);
    state.playing = null;
    $("play").textContent = "▶";
    return;
  }
  if (atEnd()) showPosition(0).catch(failed);
  $("play").textContent = "❚❚";
  state.playing = setInterval(() => {
    if (atEnd()) return play();
    showPosition(state.pos + 1).catch(failed);
  }, 700);
}

// ------------------------------------------------------------------ start

async function openMap(mapId) {
  state.mapId = mapId;
  document.title = `${mapId} · ssg console`;
  $("workspace").hidden = false;
  view = new MapView($("canvas"), $("view"));
  view.onPick = (id) => selectObject(id).catch(failed);
  view.onFps = () => state.scene && updateHud(state.scene);
  window.ssgConsole = { view, state };
  legend();
  $("cypher").value = DEFAULT_CYPHER;
  const { frames } = await api(`/maps/${enc(mapId)}/frames`);
  state.frames = frames;
  setTimelineRange();
  if (frames.length) await showPosition(frames.length - 1);
  else $("frame-label").textContent = "no frame committed yet";
  await poll();
  setInterval(poll, POLL_MS);
  document.body.dataset.readyMs = performance.now().toFixed(0);
  document.body.dataset.ready = "true";
}

function wire() {
  $("key-form").addEventListener("submit", (e) => {
    e.preventDefault();
    setApiKey($("api-key").value.trim());
    $("api-key").value = "";
    location.reload();
  });
  $("api-key").placeholder = apiKey() ? "key set (this tab)" : "API key (read role)";
  $("map-select").addEventListener("change", (e) => {
    location.href = e.target.value ? `/console?map=${enc(e.target.value)}` : "/console";
  });
  $("timeline").addEventListener("input", (e) => showPosition(Number(e.target.value)).catch(failed));
  $("play").addEventListener("click", play);
  $("text-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const text = $("text-query").value.trim();
    if (text) runTextQuery(text).catch(failed);
  });
  $("text-clear").addEventListener("click", clearTextQuery);
  $("cypher-form").addEventListener("submit", (e) => {
    e.preventDefault();
    runCypher();
  });
  $("schema").addEventListener("toggle", (e) => e.target.open && loadSchema().catch(failed), { once: true });
  $("fit").addEventListener("click", () => view && view.fit());
  $("spin").addEventListener("change", (e) => view && view.setSpin(e.target.checked));
  $("highlight").addEventListener("change", (e) => view && view.setHighlight(e.target.checked ? state.highlight : null));
  for (const box of document.querySelectorAll("[data-layer]")) {
    box.addEventListener("change", (e) => view && view.setLayer(e.target.dataset.layer, e.target.checked));
  }
}

async function boot() {
  wire();
  const mapId = new URLSearchParams(location.search).get("map");
  state.mapId = mapId;
  await loadMaps();
  if (mapId) await openMap(mapId);
  else {
    $("picker").hidden = false;
    $("live").hidden = true;
    document.body.dataset.ready = "true";
  }
}

boot().catch(failed);
