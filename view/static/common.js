// Shared by the dashboard and the AR page: one WebSocket to /ws, reconnected when it drops,
// JSON state as text and images as binary messages (view/web.py gives their layout).
"use strict";
const coplanar = {
  wallNow() { return performance.timeOrigin + performance.now(); },  // ms since the epoch, this clock
  connect(onText, onBinary, onState) {
    let ws = null;
    const open = () => {
      ws = new WebSocket(`ws://${location.host}/ws`);
      ws.binaryType = "arraybuffer";
      ws.onopen = () => onState(true);
      ws.onclose = () => { onState(false); setTimeout(open, 500); };
      ws.onerror = () => ws.close();
      ws.onmessage = (ev) => {
        try {
          if (typeof ev.data === "string") onText(ev.data); else onBinary(ev.data);
        } catch (err) {
          // A bad message must never stop the page: count it and go on with the next one.
          coplanar.bad += 1;
          console.warn("coplanar view: bad message", err);
        }
      };
    };
    open();
    return { send(obj) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(obj)); } };
  },
  // kind u8, n u8, peer id (n bytes), t f64, seq u32, JPEG (little endian)
  parseImage(buf) {
    const v = new DataView(buf);
    if (buf.byteLength < 2) throw new Error("short image message");
    const kind = v.getUint8(0), n = v.getUint8(1);
    if (buf.byteLength < 2 + n + 12) throw new Error("short image message");
    const peer = String.fromCharCode(...new Uint8Array(buf, 2, n));
    const t = v.getFloat64(2 + n, true), seq = v.getUint32(2 + n + 8, true);
    return { kind, peer, t, seq, jpeg: new Blob([new Uint8Array(buf, 2 + n + 12)], { type: "image/jpeg" }) };
  },
  setConn(ok) {
    const el = document.getElementById("conn");
    el.textContent = ok ? "live" : "disconnected, retrying…";
    el.className = ok ? "badge" : "badge off";
  },
  bad: 0,
};
