// One peer's AR view: each binary message is a JPEG frame; only the newest is drawn.
"use strict";
const ar = { frames: 0, drawn: 0, bytes: 0, delays: [], lastSeq: null, peer: null, times: [] };
window.coplanarAR = ar;
let decoding = false, next = null;
coplanar.connect(onText, onBinary, coplanar.setConn);

function onText(text) {
  const s = JSON.parse(text);
  if (s && s.peer) { ar.peer = s.peer; document.getElementById("title").textContent = `coplanar · ${s.peer}'s AR view`; }
}

function onBinary(buf) {
  const img = coplanar.parseImage(buf);
  if (img.kind !== 2) return;
  ar.frames += 1;
  ar.bytes += buf.byteLength;
  next = img;
  if (!decoding) decodeNext();
}

async function decodeNext() {
  decoding = true;
  while (next) {
    const img = next; next = null;
    try {
      const bmp = await createImageBitmap(img.jpeg);
      const canvas = document.getElementById("arview");
      if (canvas.width !== bmp.width || canvas.height !== bmp.height) { canvas.width = bmp.width; canvas.height = bmp.height; }
      canvas.getContext("2d").drawImage(bmp, 0, 0);
      bmp.close();
      const now = coplanar.wallNow();
      ar.drawn += 1;
      ar.lastSeq = img.seq;
      ar.delays.push(now - img.t * 1000);
      ar.times.push(now);
      if (ar.delays.length > 5000) { ar.delays.splice(0, 1000); ar.times.splice(0, 1000); }
      const recent = ar.times.filter((t) => now - t < 2000);
      const fps = recent.length > 1 ? (recent.length - 1) / ((recent[recent.length - 1] - recent[0]) / 1000) : 0;
      document.getElementById("arstats").textContent =
        `${fps.toFixed(1)} fps · ${(now - img.t * 1000).toFixed(0)} ms behind the frame · frame ${img.seq}`;
    } catch (err) {
      coplanar.bad += 1;  // a frame that does not decode is skipped and counted
    }
  }
  decoding = false;
}
