// Cycle the turntable frames of a shape page (no dependencies).
(function () {
  "use strict";
  const img = document.getElementById("turntable");
  if (!img) return;
  let frames = [];
  try { frames = JSON.parse(img.dataset.frames || "[]"); } catch (e) { frames = []; }
  if (frames.length < 2) return;
  frames.forEach(function (src) { const im = new Image(); im.src = src; });  // preload
  let k = 0;
  setInterval(function () { k = (k + 1) % frames.length; img.src = frames[k]; }, 500);
})();
