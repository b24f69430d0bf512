/* tagmap view: the page's own code (plotly.js is embedded beside it by tagmap/viz/viewer.py).
 * Reads the map from the JSON block #tagmap-data, draws the mesh, cameras, pose graph and path once,
 * and the chosen tag's proposals (boxes coloured by votes, labelled with their ids) and frusta on
 * every selection. The tag comes from the URL fragment #tag=NAME, else from the file (--tag).
 * After each drawing, #status carries data-rendered="1", data-tag, data-proposals and data-frusta.
 * Plotly reads trace names and text as markup (<a href>, <span style>, <br>): every name from the map
 * goes into them through plain(), which writes & < > as entities (without < no tag can form); the
 * page's own text uses the DOM's textContent. */
(function () {
  "use strict";
  var D = JSON.parse(document.getElementById("tagmap-data").textContent);
  var VOTES = [[254, 224, 139], [253, 141, 60], [215, 25, 28]];
  var BOX_EDGES = [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]];
  var FRUSTUM_EDGES = [[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]];

  function decode(s, Type) {
    var bin = atob(s), n = bin.length, u8 = new Uint8Array(n);
    for (var i = 0; i < n; i++) u8[i] = bin.charCodeAt(i);
    return new Type(u8.buffer);
  }

  function votesColour(v, lo, hi) {
    var t = hi <= lo ? 1 : Math.min(1, Math.max(0, (v - lo) / (hi - lo)));
    var seg = Math.min(Math.floor(t * (VOTES.length - 1)), VOTES.length - 2);
    var f = t * (VOTES.length - 1) - seg, a = VOTES[seg], b = VOTES[seg + 1], c = [];
    for (var k = 0; k < 3; k++) c.push(Math.round(a[k] + f * (b[k] - a[k])));
    return "rgb(" + c.join(",") + ")";
  }

  function corner(b, i) {
    return [i & 1 ? b[3] : b[0], i & 2 ? b[4] : b[1], i & 4 ? b[5] : b[2]];
  }

  function segments(pairsOf, pointOf, n) {
    var x = [], y = [], z = [];
    for (var i = 0; i < n; i++) {
      var pairs = pairsOf(i);
      for (var e = 0; e < pairs.length; e++) {
        var a = pointOf(i, pairs[e][0]), b = pointOf(i, pairs[e][1]);
        x.push(a[0], b[0], null); y.push(a[1], b[1], null); z.push(a[2], b[2], null);
      }
    }
    return {x: x, y: y, z: z};
  }

  function fmt(v) { return (Math.round(v * 100) / 100).toFixed(2); }

  function plain(s) {  // a map's text as plotly shows it: literally, never as its markup
    return String(s).replace(/&/g, "&amp;").replace(/</g, "&lt;").replace(/>/g, "&gt;");
  }

  // --- the parts drawn once -------------------------------------------------------------------------------
  var staticTraces = [];
  if (D.mesh) {
    var P = decode(D.mesh.positions, Float32Array), T = decode(D.mesh.indices, Uint32Array);
    var nv = P.length / 3, nt = T.length / 3;
    var mx = new Float32Array(nv), my = new Float32Array(nv), mz = new Float32Array(nv);
    for (var v = 0; v < nv; v++) { mx[v] = P[3 * v]; my[v] = P[3 * v + 1]; mz[v] = P[3 * v + 2]; }
    var ti = new Int32Array(nt), tj = new Int32Array(nt), tk = new Int32Array(nt);
    for (var t = 0; t < nt; t++) { ti[t] = T[3 * t]; tj[t] = T[3 * t + 1]; tk[t] = T[3 * t + 2]; }
    var mesh = {type: "mesh3d", name: "mesh (" + nt.toLocaleString("en") + " triangles)", x: mx, y: my, z: mz,
      i: ti, j: tj, k: tk, hoverinfo: "skip", showlegend: true, showscale: false, opacity: 1,
      lighting: {ambient: 0.65, diffuse: 0.55, specular: 0.05, roughness: 0.9}};
    if (D.mesh.colors) {
      var C = decode(D.mesh.colors, Uint8Array), vc = new Array(nv);
      for (var c = 0; c < nv; c++) vc[c] = "rgb(" + C[3 * c] + "," + C[3 * c + 1] + "," + C[3 * c + 2] + ")";
      mesh.vertexcolor = vc;
    } else {
      var up = D.up, h = new Float32Array(nv);
      for (var q = 0; q < nv; q++) h[q] = mx[q] * up[0] + my[q] * up[1] + mz[q] * up[2];
      mesh.intensity = h;
      mesh.colorscale = [[0, "rgb(120,120,120)"], [1, "rgb(225,225,225)"]];
    }
    staticTraces.push(mesh);
  }
  var centres = decode(D.cameras.centres, Float32Array);
  (function () {
    var x = [], y = [], z = [], text = [];
    for (var i = 0; i < D.cameras.n; i++) {
      x.push(centres[3 * i]); y.push(centres[3 * i + 1]); z.push(centres[3 * i + 2]); text.push(plain(D.cameras.ids[i]));
    }
    staticTraces.push({type: "scatter3d", mode: "markers", name: "cameras (" + D.cameras.n + ")", x: x, y: y, z: z,
      text: text, hoverinfo: "text", marker: {size: 2, color: "rgb(70,70,70)"}});
  })();
  if (D.graph) {
    var G = decode(D.graph.nodes, Float32Array), E = decode(D.graph.edges, Uint32Array);
    var gl = segments(function (i) { return [[E[2 * i], E[2 * i + 1]]]; },
      function (_i, n) { return [G[3 * n], G[3 * n + 1], G[3 * n + 2]]; }, E.length / 2);
    staticTraces.push({type: "scatter3d", mode: "lines", name: "pose graph (" + (G.length / 3) + " nodes, " +
      (E.length / 2) + " edges)", x: gl.x, y: gl.y, z: gl.z, hoverinfo: "skip",
      line: {color: "rgb(44,160,44)", width: 2}, opacity: 0.6});
  }
  if (D.ask) {
    if (D.ask.path && D.ask.path.length) {
      var px = [], py = [], pz = [];
      D.ask.path.forEach(function (p) { px.push(p[0]); py.push(p[1]); pz.push(p[2]); });
      staticTraces.push({type: "scatter3d", mode: "lines+markers", name: "path" +
        (D.ask.length_m != null ? " (" + fmt(D.ask.length_m) + " m)" : ""), x: px, y: py, z: pz,
        line: {color: "rgb(255,0,255)", width: 6}, marker: {size: 2, color: "rgb(255,0,255)"}, hoverinfo: "skip"});
    }
    var g = D.ask.goal;
    if (g && g.point) {
      staticTraces.push({type: "scatter3d", mode: "markers+text", name: "goal", x: [g.point[0]], y: [g.point[1]],
        z: [g.point[2]], text: ["goal: " + plain(g.proposal_id || g.tag || "")], textposition: "top center",
        marker: {size: 7, color: "rgb(255,0,255)", symbol: "diamond", line: {color: "black", width: 1}}});
    }
    if (g && g.box) {
      var gb = segments(function () { return BOX_EDGES; }, function (_i, k) { return corner(g.box, k); }, 1);
      staticTraces.push({type: "scatter3d", mode: "lines", name: "goal box", x: gb.x, y: gb.y, z: gb.z,
        hoverinfo: "skip", line: {color: "rgb(255,0,255)", width: 3, dash: "dash"}});
    }
  }

  // --- tags -------------------------------------------------------------------------------------------------
  var byName = {};
  D.tags.forEach(function (t) { byName[t[0]] = t; });
  var frustumCorners = D.frusta.n ? decode(D.frusta.corners, Float32Array) : new Float32Array(0);

  function tagTraces(tag) {
    var entry = byName[tag], props = entry[2], rows = entry[3], out = [];
    var lo = Infinity, hi = -Infinity;
    props.forEach(function (p) { lo = Math.min(lo, p[1]); hi = Math.max(hi, p[1]); });
    var lx = [], ly = [], lz = [], lt = [], lc = [];
    props.forEach(function (p, idx) {
      var box = p.slice(3, 9), colour = votesColour(p[1], lo, hi);
      var s = segments(function () { return BOX_EDGES; }, function (_i, k) { return corner(box, k); }, 1);
      var hover = plain(p[0]) + "<br>" + p[1] + " votes, level " + p[2] + "<br>[" + box.slice(0, 3).map(fmt).join(", ") +
        "] - [" + box.slice(3).map(fmt).join(", ") + "] m";
      out.push({type: "scatter3d", mode: "lines", name: plain(p[0]) + " (" + p[1] + " votes)", legendgroup: "proposals",
        showlegend: idx < 8, x: s.x, y: s.y, z: s.z, text: s.x.map(function () { return hover; }),
        hoverinfo: "text", line: {color: colour, width: idx === 0 ? 8 : 5}});
      lx.push((box[0] + box[3]) / 2); ly.push((box[1] + box[4]) / 2); lz.push(box[5]);
      lt.push(plain(p[0])); lc.push(colour);
    });
    if (props.length) {
      out.push({type: "scatter3d", mode: "text", name: "proposal ids", x: lx, y: ly, z: lz, text: lt,
        textposition: "top center", textfont: {size: 12, color: "rgb(40,40,40)"}, hoverinfo: "skip",
        showlegend: false});
    }
    if (rows.length) {
      var f = segments(function () { return FRUSTUM_EDGES; }, function (i, k) {
        var o = 15 * rows[i] + 3 * k; return [frustumCorners[o], frustumCorners[o + 1], frustumCorners[o + 2]];
      }, rows.length);
      var label = "frusta (" + rows.length + (entry[4] > rows.length ? " of " + entry[4] : "") + ")";
      out.push({type: "scatter3d", mode: "lines", name: label, x: f.x, y: f.y, z: f.z, hoverinfo: "skip",
        line: {color: "rgb(31,119,180)", width: 2}, opacity: 0.8});
    }
    return out;
  }

  // --- page -------------------------------------------------------------------------------------------------
  var plot = document.getElementById("plot"), status = document.getElementById("status");
  var list = document.getElementById("tag-list"), search = document.getElementById("tag-search");
  var detail = document.getElementById("tag-detail"), notice = document.getElementById("notice");
  var camera = {up: {x: D.up[0], y: D.up[1], z: D.up[2]}, eye: {x: D.eye[0], y: D.eye[1], z: D.eye[2]}};
  var layout = {margin: {l: 0, r: 0, t: 0, b: 0}, uirevision: "map", paper_bgcolor: "white",
    legend: {x: 0.01, y: 0.99, bgcolor: "rgba(255,255,255,0.8)", font: {size: 11}},
    scene: {aspectmode: "data", camera: camera, xaxis: {title: {text: "x (m)"}}, yaxis: {title: {text: "y (m)"}},
      zaxis: {title: {text: "z (m)"}}}};
  var config = {displaylogo: false, responsive: true};
  var current = null;

  function showDetail(tag) {
    var entry = byName[tag], props = entry[2];
    detail.textContent = "";
    var h = document.createElement("h2");
    h.textContent = tag + " (" + entry[1] + " viewpoints)";
    detail.appendChild(h);
    if (!props.length) {
      var p = document.createElement("p");
      p.textContent = "no region: too few viewpoints agree";
      detail.appendChild(p);
    }
    var lo = Infinity, hi = -Infinity;
    props.forEach(function (q) { lo = Math.min(lo, q[1]); hi = Math.max(hi, q[1]); });
    var ul = document.createElement("ul");
    props.forEach(function (q) {
      var li = document.createElement("li"), sw = document.createElement("span");
      sw.className = "swatch"; sw.style.background = votesColour(q[1], lo, hi);
      li.appendChild(sw);
      li.appendChild(document.createTextNode(q[0] + ": " + q[1] + " votes, size " +
        [q[6] - q[3], q[7] - q[4], q[8] - q[5]].map(fmt).join(" x ") + " m"));
      ul.appendChild(li);
    });
    detail.appendChild(ul);
  }

  function select(tag) {
    if (!byName[tag]) return;
    current = tag;
    var traces = staticTraces.concat(tagTraces(tag));
    status.setAttribute("data-rendered", "0");
    Array.prototype.forEach.call(list.children, function (li) {
      li.classList.toggle("selected", li.getAttribute("data-tag") === tag);
    });
    showDetail(tag);
    Plotly.react(plot, traces, layout, config).then(function () {
      var entry = byName[tag];
      status.setAttribute("data-tag", tag);
      status.setAttribute("data-proposals", String(entry[2].length));
      status.setAttribute("data-frusta", String(entry[3].length));
      status.setAttribute("data-rendered", "1");
      status.textContent = "showing " + tag + ": " + entry[2].length + " proposals, " + entry[3].length + " frusta";
    });
  }

  function fromHash() {
    var m = /(?:^#|&)tag=([^&]*)/.exec(window.location.hash || "");
    if (!m) return null;
    try { return decodeURIComponent(m[1].replace(/\+/g, " ")); } catch (e) { return m[1]; }
  }

  function norm(s) { return String(s).trim().toLowerCase().replace(/_/g, " ").replace(/\s+/g, " "); }

  function resolve(name) {
    if (name == null) return null;
    if (byName[name]) return name;
    var n = norm(name);
    for (var i = 0; i < D.tags.length; i++) if (norm(D.tags[i][0]) === n) return D.tags[i][0];
    return null;
  }

  D.tags.forEach(function (t) {
    var li = document.createElement("li");
    li.setAttribute("data-tag", t[0]);
    var name = document.createElement("span"), count = document.createElement("span");
    name.textContent = t[0]; count.textContent = t[1] + (t[2].length ? "" : " ·");
    count.className = "count"; count.title = t[1] + " viewpoints" + (t[2].length ? "" : ", no region");
    li.appendChild(name); li.appendChild(count);
    li.addEventListener("click", function () { window.location.hash = "tag=" + encodeURIComponent(t[0]); });
    list.appendChild(li);
  });
  search.addEventListener("input", function () {
    var q = norm(search.value);
    Array.prototype.forEach.call(list.children, function (li) {
      li.style.display = norm(li.getAttribute("data-tag")).indexOf(q) >= 0 ? "" : "none";
    });
  });
  window.addEventListener("hashchange", function () {
    var want = fromHash(), tag = resolve(want);
    if (tag) { notice.textContent = ""; select(tag); }
    else if (want != null) notice.textContent = "#tag=" + want + ": not a tag of this map";
  });

  var wanted = fromHash(), first = resolve(wanted);
  if (wanted != null && !first) notice.textContent = "#tag=" + wanted + ": not a tag of this map; showing " + D.initial_tag;
  first = first || resolve(D.initial_tag) || (D.tags.length ? D.tags[0][0] : null);
  if (first) select(first);
  else {
    Plotly.react(plot, staticTraces, layout, config).then(function () {
      status.setAttribute("data-rendered", "1"); status.setAttribute("data-tag", "");
      status.textContent = "the map has no tags";
    });
  }
})();
