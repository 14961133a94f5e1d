// `appliance bench display`'s page: the box's views over one transport (?transport=ws or mjpeg),
// and, on every animation frame, which frame each view shows, read from the synthetic box's
// barcode (appliance/display/synthetic.py). Both transports are timed the same way: the first
// animation frame that shows a new barcode, on the wall clock the gateway also reads.
"use strict";

(() => {
  const p = new URLSearchParams(location.search);
  const transport = p.get("transport") || "ws";
  const box = p.get("box") || "box0";
  const views = (p.get("views") || "side").split(",");
  const BITS = 12;
  const seen = [];                 // [view index, barcode, wall ms]
  const shown = views.map(() => 0);
  const last = views.map(() => -1);
  const probe = document.createElement("canvas").getContext("2d", { willReadFrequently: true });
  const sources = [];              // per view: an <img> (mjpeg) or a <canvas> (ws)
  window.bench = { seen, shown, transport, errors: [] };

  for (const v of views) {
    let el;
    if (transport === "mjpeg") {
      el = document.createElement("img");
      el.src = `/bench/mjpeg?box=${encodeURIComponent(box)}&view=${encodeURIComponent(v)}`;
    } else {
      el = document.createElement("canvas");
      el.width = 640; el.height = 480;
    }
    el.style.width = "320px";
    document.getElementById("views").append(el);
    sources.push(el);
  }

  if (transport === "ws") {
    const ws = new WebSocket("ws://" + location.host + "/ws");
    ws.binaryType = "arraybuffer";
    ws.onopen = () => ws.send(JSON.stringify({ type: "hello", box, views }));
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") return;
      const n = new DataView(ev.data).getUint32(0);
      const head = JSON.parse(new TextDecoder().decode(new Uint8Array(ev.data, 4, n)));
      const t0 = performance.now();
      const i = views.indexOf(head.view);
      createImageBitmap(new Blob([new Uint8Array(ev.data, 4 + n)], { type: "image/jpeg" })).then((bmp) => {
        const c = sources[i];
        if (c.width !== bmp.width) { c.width = bmp.width; c.height = bmp.height; }
        c.getContext("2d").drawImage(bmp, 0, 0);
        bmp.close();
        ws.send(JSON.stringify({ type: "ack", id: head.id, draw_ms: performance.now() - t0 }));
      });
    };
  }

  function read(el) {
    const w = el.naturalWidth || el.width, h = el.naturalHeight || el.height;
    if (!w || !h) return -1;
    const bw = Math.floor(w / BITS), bh = Math.max(8, Math.floor(h / 24));
    probe.canvas.width = BITS; probe.canvas.height = 1;
    // one pixel from the middle of each block: the barcode's row, scaled down to BITS x 1
    for (let b = 0; b < BITS; b++) probe.drawImage(el, b * bw + bw / 2, bh / 2, 1, 1, b, 0, 1, 1);
    const px = probe.getImageData(0, 0, BITS, 1).data;
    let k = 0;
    for (let b = 0; b < BITS; b++) if (px[4 * b] + px[4 * b + 1] + px[4 * b + 2] > 3 * 127) k |= 1 << b;
    return k;
  }

  function frame() {
    const now = performance.timeOrigin + performance.now();
    sources.forEach((el, i) => {
      try {
        const k = read(el);
        if (k >= 0 && k !== last[i]) { last[i] = k; shown[i] += 1; seen.push([i, k, now]); }
      } catch (e) { window.bench.errors.push(String(e)); }
    });
    requestAnimationFrame(frame);
  }
  requestAnimationFrame(frame);
})();
