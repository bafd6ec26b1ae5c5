// The nac_ros cockpit page: talks to cockpit_node over one websocket (/ws).
// Server → page: JSON {type: hello | track | state | bags | reply | pong}, and binary camera frames
// (8-byte header: uint16 width, uint16 height, uint8 channels, 3 pad; then the pixels, row-major).
// Page → server: {type: "input", steer, throttle} whenever the held input changes, and requests
// {type: record | reset | pause | bags}. The server turns input into commands (sim/actions.py).
"use strict";
(() => {
  // event.code → what it means; codes are keyboard positions, so WASD works on any layout.
  const KEYS = {
    ArrowUp: "up", KeyW: "up", ArrowDown: "down", KeyS: "down",
    ArrowLeft: "left", KeyA: "left", ArrowRight: "right", KeyD: "right", Space: "brake",
  };
  const STEER = { LEFT: 0, STRAIGHT: 1, RIGHT: 2 };
  const THROTTLE = { ACCELERATE: 0, HOLD: 1, BRAKE: 2 };
  const TRAIL_MAX = 4000;
  const RESET_JUMP_M = 1.0;

  const $ = (id) => document.getElementById(id);
  const cockpit = {  // exposed for the tests and the bench
    connected: false, hello: null, state: null, track: null, bags: [], images: 0, lastImageAt: 0,
    input: { steer: STEER.STRAIGHT, throttle: THROTTLE.HOLD }, inputLog: [], pongs: [], replies: [],
  };
  window.cockpit = cockpit;

  // ---- input: keyboard (real keydown / keyup) and gamepad -------------------------------------
  const held = new Set();
  let pad = { steer: STEER.STRAIGHT, throttle: THROTTLE.HOLD, id: null };

  function keyboardInput() {
    const left = held.has("left"), right = held.has("right");
    const steer = left && !right ? STEER.LEFT : right && !left ? STEER.RIGHT : STEER.STRAIGHT;
    const throttle = held.has("brake") || held.has("down") ? THROTTLE.BRAKE
      : held.has("up") ? THROTTLE.ACCELERATE : THROTTLE.HOLD;
    return { steer, throttle };
  }

  function combinedInput() {  // a key that acts wins over a centred stick; braking wins over accelerating
    const k = keyboardInput();
    const steer = k.steer !== STEER.STRAIGHT ? k.steer : pad.steer;
    const throttles = [k.throttle, pad.throttle];
    const throttle = throttles.includes(THROTTLE.BRAKE) ? THROTTLE.BRAKE
      : throttles.includes(THROTTLE.ACCELERATE) ? THROTTLE.ACCELERATE : THROTTLE.HOLD;
    return { steer, throttle };
  }

  function inputChanged(eventTime) {
    const next = combinedInput();
    for (const el of document.querySelectorAll(".key")) el.classList.toggle("held", held.has(el.dataset.key));
    if (next.steer === cockpit.input.steer && next.throttle === cockpit.input.throttle) return;
    cockpit.input = next;
    // wall-clock time of the event (ms since the epoch), for the latency bench
    cockpit.inputLog.push({ t: performance.timeOrigin + (eventTime ?? performance.now()), ...next });
    if (cockpit.inputLog.length > 10000) cockpit.inputLog.shift();
    sendInput();
  }

  window.addEventListener("keydown", (e) => {
    const what = KEYS[e.code];
    if (!what || e.ctrlKey || e.metaKey || e.altKey) return;
    e.preventDefault();  // no scrolling, and space must not "click" a focused button
    if (e.repeat && held.has(what)) return;
    held.add(what);
    inputChanged(e.timeStamp);
  });
  window.addEventListener("keyup", (e) => {
    const what = KEYS[e.code];
    if (!what) return;
    e.preventDefault();
    held.delete(what);
    inputChanged(e.timeStamp);
  });
  // A key released while the window had no focus sends no keyup: let go of everything instead.
  const releaseAll = () => { held.clear(); inputChanged(); };
  window.addEventListener("blur", releaseAll);
  document.addEventListener("visibilitychange", () => { if (document.hidden) releaseAll(); });

  function readGamepad() {
    const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter(Boolean) : [];
    const gp = pads[0];
    if (!gp) {
      if (pad.id !== null) { pad = { steer: STEER.STRAIGHT, throttle: THROTTLE.HOLD, id: null }; inputChanged(); }
      $("gamepad").textContent = "no gamepad (press a button on it to connect)";
      return;
    }
    const b = (i) => gp.buttons[i] ? gp.buttons[i].value || (gp.buttons[i].pressed ? 1 : 0) : 0;
    const x = gp.axes[0] || 0;  // standard mapping: left stick x, d-pad 14/15, RT 7 / A 0, LT 6 / B 1
    const left = x < -0.5 || b(14) > 0.5, right = x > 0.5 || b(15) > 0.5;
    const accelerate = b(7) > 0.3 || b(0) > 0.5 || b(12) > 0.5, brake = b(6) > 0.3 || b(1) > 0.5 || b(13) > 0.5;
    const next = {
      steer: left && !right ? STEER.LEFT : right && !left ? STEER.RIGHT : STEER.STRAIGHT,
      throttle: brake ? THROTTLE.BRAKE : accelerate ? THROTTLE.ACCELERATE : THROTTLE.HOLD, id: gp.id,
    };
    $("gamepad").textContent = `gamepad: ${gp.id}`;
    if (next.steer !== pad.steer || next.throttle !== pad.throttle || next.id !== pad.id) { pad = next; inputChanged(); }
  }
  setInterval(readGamepad, 16);

  // ---- the connection ----------------------------------------------------------------------------
  let ws = null;
  let retry = 250;
  let requestId = 0;

  function send(obj) {
    if (ws && ws.readyState === WebSocket.OPEN) { ws.send(JSON.stringify(obj)); return true; }
    return false;
  }
  function sendInput() { send({ type: "input", ...cockpit.input }); }
  const inFlight = new Set();  // request types awaiting their reply: a double click sends one, not two
  function request(type, extra) {
    if (inFlight.has(type)) return null;
    const id = ++requestId;
    if (!send({ type, id, ...extra })) { notice(`not connected: cannot ${type}`, true); return null; }
    inFlight.add(type);
    const el = $(type); if (el) el.disabled = true;
    return id;
  }
  function replied(type) { inFlight.delete(type); const el = $(type); if (el) el.disabled = false; }
  cockpit.send = send;
  cockpit.ping = () => send({ type: "ping", t: performance.now() });

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws`);
    ws.binaryType = "arraybuffer";
    ws.onopen = () => {
      retry = 250;
      cockpit.connected = true;
      setConnection(true);
      sendInput();  // a key may be held already
    };
    ws.onclose = () => {
      cockpit.connected = false;
      setConnection(false);
      setTimeout(connect, retry);
      retry = Math.min(retry * 2, 4000);
    };
    ws.onmessage = (e) => {
      if (e.data instanceof ArrayBuffer) { drawImage(e.data); return; }
      const msg = JSON.parse(e.data);
      const handler = HANDLERS[msg.type];
      if (handler) handler(msg);
    };
  }

  function setConnection(on) {
    const el = $("connection");
    el.textContent = on ? "connected" : "disconnected: retrying…";
    el.className = `badge ${on ? "on" : "off"}`;
  }

  function notice(text, error) {
    const el = $("notice");
    el.textContent = text;
    el.className = `notice${error ? " error" : ""}`;
  }

  const HANDLERS = {
    hello: (msg) => {
      cockpit.hello = msg;
      if (!msg.drive) notice("watch only: this cockpit does not drive (drive:=false)");
      for (const el of document.querySelectorAll(".coach-only")) el.hidden = !msg.coach;
      if (msg.coach) notice("coaching: press start and the policy drives; hold any driving key to take over, release to hand back");
    },
    track: (msg) => { cockpit.track = msg.description; buildTrack(msg.description); drawMap(); },
    state: (msg) => { onState(msg); },
    bags: (msg) => { cockpit.bags = msg.bags; $("bag-dir").textContent = `in ${msg.bag_dir}`; drawBags(msg.bags); },
    reply: (msg) => { replied(msg.request); cockpit.replies.push(msg); notice(msg.message, !msg.ok); },
    pong: (msg) => {
      const rtt = performance.now() - msg.t;
      cockpit.pongs.push(rtt);
      if (cockpit.onPong) cockpit.onPong(rtt);  // the latency bench awaits this
    },
  };

  // ---- camera --------------------------------------------------------------------------------------
  const camera = $("camera");
  const cameraCtx = camera.getContext("2d");

  function drawImage(buffer) {
    const head = new DataView(buffer, 0, 8);
    const w = head.getUint16(0, true), h = head.getUint16(2, true), ch = head.getUint8(4);
    const px = new Uint8Array(buffer, 8);
    if (camera.width !== w || camera.height !== h) { camera.width = w; camera.height = h; }
    const img = cameraCtx.createImageData(w, h);
    for (let i = 0, j = 0; i < w * h; i++, j += ch) {
      const o = 4 * i;
      img.data[o] = px[j]; img.data[o + 1] = px[j + (ch > 1 ? 1 : 0)]; img.data[o + 2] = px[j + (ch > 1 ? 2 : 0)];
      img.data[o + 3] = 255;
    }
    cameraCtx.putImageData(img, 0, 0);  // scaled up by CSS, image-rendering: pixelated (nearest-neighbour)
    cockpit.images++;
    cockpit.lastImageAt = performance.now();
  }

  // ---- the top-down map (geometry as sim/track.py: a stadium, centreline radius R) --------------------
  const map = $("map");
  const mapCtx = map.getContext("2d");
  let trackLayer = null, toPx = null, scale = 1;
  let trail = [];
  let trailEpisode = null;

  function poseAt(c, s, d) {  // Track.pose_at: world (x, y) at arc length s and lateral offset d
    const L2 = c.straight_length / 2, R = c.radius, PI = Math.PI;
    const length = 2 * c.straight_length + 2 * PI * R;
    s = ((s % length) + length) % length;
    const a1 = L2, a2 = L2 + PI * R, a3 = a2 + 2 * L2, a4 = L2 + 2 * PI * R + 2 * L2;
    const r = R - d;
    if (s < a1) return [s, -R + d];
    if (s < a2) { const phi = (s - a1) / R - PI / 2; return [L2 + r * Math.cos(phi), r * Math.sin(phi)]; }
    if (s < a3) return [L2 - (s - a2), R - d];
    if (s < a4) { const phi = (s - a3) / R + PI / 2; return [-L2 + r * Math.cos(phi), r * Math.sin(phi)]; }
    return [-L2 + (s - a4), -R + d];
  }

  function strokeOffset(ctx, c, d, width, colour, dash) {
    const length = 2 * c.straight_length + 2 * Math.PI * c.radius;
    ctx.beginPath();
    for (let i = 0; i <= 480; i++) {
      const [x, y] = toPx(...poseAt(c, (i / 480) * length, d));
      if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
    }
    ctx.closePath();
    ctx.lineWidth = width; ctx.strokeStyle = colour; ctx.setLineDash(dash || []);
    ctx.stroke();
    ctx.setLineDash([]);
  }

  function buildTrack(desc) {
    const c = desc.config;
    const wall = c.lane_width + c.shoulder;
    const halfY = c.radius + wall + c.wall_thickness + 1.0, halfX = c.straight_length / 2 + halfY;  // ground_extent
    scale = Math.min(map.width / (2 * halfX), map.height / (2 * halfY));
    toPx = (x, y) => [map.width / 2 + x * scale, map.height / 2 - y * scale];
    trackLayer = document.createElement("canvas");
    trackLayer.width = map.width; trackLayer.height = map.height;
    const ctx = trackLayer.getContext("2d");
    ctx.fillStyle = "#3e5a37"; ctx.fillRect(0, 0, map.width, map.height);  // grass
    strokeOffset(ctx, c, 0, 2 * wall * scale, "#968c78");  // shoulders (gravel)
    strokeOffset(ctx, c, 0, 2 * c.lane_width * scale, "#3c3c40");  // asphalt
    for (const sign of [1, -1]) {
      strokeOffset(ctx, c, sign * (wall + c.wall_thickness / 2), Math.max(2, c.wall_thickness * scale), "#111");  // walls
      strokeOffset(ctx, c, sign * c.lane_width, 1.5, "#f5f5f5");  // edge lines
    }
    strokeOffset(ctx, c, 0, 1.2, "#f5f5f5", [0.5 * scale, 0.5 * scale]);  // dashed lane divider
    const [sx0, sy0] = toPx(...poseAt(c, 0, -c.lane_width)), [sx1, sy1] = toPx(...poseAt(c, 0, c.lane_width));
    ctx.beginPath(); ctx.moveTo(sx0, sy0); ctx.lineTo(sx1, sy1); ctx.lineWidth = 3; ctx.strokeStyle = "#c82828"; ctx.stroke();
    ctx.fillStyle = "#f39c12";
    for (const ob of desc.obstacles || []) {  // Obstacle.corners
      const cs = Math.cos(ob.yaw), sn = Math.sin(ob.yaw), hl = ob.length / 2, hw = ob.width / 2;
      ctx.beginPath();
      [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]].forEach(([lx, ly], i) => {
        const [px, py] = toPx(ob.x + lx * cs - ly * sn, ob.y + lx * sn + ly * cs);
        if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      });
      ctx.closePath(); ctx.fill();
    }
  }

  function drawMap() {
    if (!trackLayer) {
      mapCtx.fillStyle = "#3e5a37"; mapCtx.fillRect(0, 0, map.width, map.height);
      mapCtx.fillStyle = "#ddd"; mapCtx.fillText("waiting for track/description from sim_node…", 20, 30);
      return;
    }
    mapCtx.drawImage(trackLayer, 0, 0);
    if (trail.length > 1) {
      mapCtx.beginPath();
      trail.forEach(([x, y], i) => { const [px, py] = toPx(x, y); if (i === 0) mapCtx.moveTo(px, py); else mapCtx.lineTo(px, py); });
      mapCtx.lineWidth = 2; mapCtx.strokeStyle = "#4fa3e0"; mapCtx.stroke();
    }
    const odom = cockpit.state && cockpit.state.odom;
    if (odom) {  // the car: a triangle pointing along its yaw, at least 12 px long so it stays visible
      const [px, py] = toPx(odom.x, odom.y), len = Math.max(12, 0.46 * scale), wid = len * 0.6;
      mapCtx.save(); mapCtx.translate(px, py); mapCtx.rotate(-odom.yaw);
      mapCtx.beginPath(); mapCtx.moveTo(len / 2, 0); mapCtx.lineTo(-len / 2, wid / 2); mapCtx.lineTo(-len / 2, -wid / 2);
      mapCtx.closePath(); mapCtx.fillStyle = "#ff5252"; mapCtx.fill(); mapCtx.lineWidth = 1; mapCtx.strokeStyle = "#fff"; mapCtx.stroke();
      mapCtx.restore();
    }
  }

  function updateTrail(state) {
    const odom = state.odom;
    if (!odom) return;
    const episode = state.episode.episode;
    const last = trail[trail.length - 1];
    const jumped = last && Math.hypot(odom.x - last[0], odom.y - last[1]) > RESET_JUMP_M;
    if (jumped || (episode !== null && trailEpisode !== null && episode !== trailEpisode)) trail = [];
    if (episode !== null) trailEpisode = episode;
    if (!last || jumped || Math.hypot(odom.x - last[0], odom.y - last[1]) > 0.02) trail.push([odom.x, odom.y]);
    if (trail.length > TRAIL_MAX) trail.shift();
  }

  // ---- numbers, buttons, bags ------------------------------------------------------------------------
  const fmt = (v, digits = 2, unit = "") => (v === null || v === undefined ? "–" : `${Number(v).toFixed(digits)}${unit}`);

  function onState(state) {
    cockpit.state = state;
    updateTrail(state);
    drawMap();
    const ep = state.episode, cmd = state.command, odom = state.odom;
    $("speed").textContent = odom ? fmt(odom.speed, 2, " m/s") : "–";
    $("setpoint").textContent = cmd ? fmt(cmd.linear_x, 1, " m/s") : "–";
    $("action").textContent = cmd ? `${cmd.action} ${cmd.name}` : (state.drive ? "–" : "watch only");
    $("reward").textContent = fmt(ep.reward, 3);
    $("episode").textContent = ep.episode === null ? "waiting for the first step" : `${ep.episode}, step ${ep.steps}`;
    $("return").textContent = fmt(ep.return, 2);
    const end = ep.last_end;
    $("last-end").textContent = end ? `${end.reason} (episode ${end.episode}: ${end.steps} steps, return ${fmt(end.return, 1)})` : "–";
    const rec = state.recording;
    const recButton = $("record");
    recButton.textContent = rec ? "■ stop recording" : "● record";
    recButton.classList.toggle("active", !!rec);
    $("recording").textContent = rec ? `${rec.name}: ${rec.steps} steps, ${Math.floor(rec.seconds)} s` : "";
    const pauseButton = $("pause");
    pauseButton.textContent = state.paused ? "▶ resume" : "❚❚ pause";
    pauseButton.classList.toggle("active", state.paused);
    for (const id of ["record", "reset", "pause", "coach"]) $(id).disabled = inFlight.has(id);
    if (state.coach) showCoach(state.coach);
    $("hint").textContent = hintFor(state);
  }

  function showCoach(coach) {
    const driver = $("coach-driver");
    driver.textContent = !coach.started ? "nobody: press start" : coach.driver === "person" ? "you (release the keys to hand back)" : "the policy";
    driver.className = coach.started ? `driver-${coach.driver}` : "";
    const a = coach.advice;
    $("coach-advice").textContent = a ? `${a.action} ${a.name}` + (a.prob === null ? "" : `, π ${fmt(a.prob, 2)}, gap ${fmt(a.gap, 2)}`) : "– (no word from policy_node)";
    $("coach-counts").textContent = `${coach.takeovers} (${coach.person_steps} steps by you, ${coach.policy_steps} by the policy)`;
    $("coach").textContent = coach.started ? "■ stop: nobody drives" : "▶ start: the policy drives";
    $("coach").classList.toggle("active", coach.started);
  }

  function hintFor(state) {
    if (state.odom_age_s === null || state.odom_age_s > 2) return "waiting for sim_node…";
    if (state.paused) return "paused";
    const still = state.odom && Math.abs(state.odom.speed) < 0.05;
    if (still && (state.step_age_s === null || state.step_age_s > 1)) {
      const coach = state.coach;
      if (coach && coach.started && coach.driver === "policy") return "the policy keeps the car standing and the sim waits: hold ↑ (or W) to help it off";
      if (coach && !coach.started) return "press ▶ start and the policy drives";
      return state.drive ? "the sim waits for you: hold ↑ (or W) to drive" : "the sim waits for a driver";
    }
    return "";
  }

  function drawBags(bags) {
    const body = document.querySelector("#bags tbody");
    body.replaceChildren();
    for (const b of bags) {
      const tr = document.createElement("tr");
      const cell = (text, cls) => { const td = document.createElement("td"); td.textContent = text; if (cls) td.className = cls; tr.appendChild(td); };
      cell(b.name);
      if (b.report) {  // nac-inspect's report beside the bag (nac-inspect --bag BAG writes BAG.inspect/)
        const link = document.createElement("a");
        link.href = b.report; link.target = "_blank"; link.textContent = "report"; link.className = "report";
        tr.lastChild.append(" ", link);
      }
      if (b.error) {
        cell(b.error, "error"); tr.lastChild.colSpan = 5;
      } else {
        cell(String(b.episodes), "num"); cell(String(b.steps), "num"); cell(fmt(b.mean_return, 1), "num");
        cell(Object.entries(b.end_reasons).map(([k, v]) => `${k} ${v}`).join(", ") || "–");
        cell(`${(b.size_bytes / 1e6).toFixed(1)} MB`, "num");
      }
      body.appendChild(tr);
    }
    if (!bags.length) { const tr = document.createElement("tr"); tr.innerHTML = "<td colspan=6>no bags yet: press ● record</td>"; body.appendChild(tr); }
  }

  const DOUBLE_CLICK_MS = 400;  // a second click this soon is the same click (a double click starts, not stops)
  function button(id, action) {
    let last = -Infinity;
    $(id).addEventListener("click", (e) => {
      e.currentTarget.blur();  // focus back to the page: keys drive
      if (e.timeStamp - last < DOUBLE_CLICK_MS) return;
      last = e.timeStamp;
      action();
    });
  }
  button("record", () => request("record", { on: !(cockpit.state && cockpit.state.recording) }));
  button("reset", () => { trail = []; request("reset"); });
  button("pause", () => request("pause", { on: !(cockpit.state && cockpit.state.paused) }));
  button("refresh", () => request("bags"));
  button("coach", () => request("coach", { on: !(cockpit.state && cockpit.state.coach && cockpit.state.coach.started) }));

  drawMap();
  connect();
})();
