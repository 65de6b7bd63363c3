// sogm serve: the filter of the sessions table and the frame slider of the predictions page.
"use strict";
(function () {
  const filter = document.getElementById("filter");
  if (filter) {
    filter.addEventListener("input", function () {
      const q = filter.value.toLowerCase();
      for (const row of document.querySelectorAll("table.filterable tbody tr")) {
        row.hidden = q !== "" && !row.textContent.toLowerCase().includes(q);
      }
    });
  }
  const scrub = document.getElementById("scrub");
  if (scrub) {
    const img = document.getElementById("frame");
    const stamp = document.getElementById("stamp");
    const times = scrub.dataset.times.split(",");
    let pending = null;
    // One request at a time: a frame is a network forward pass on the server.
    scrub.addEventListener("input", function () {
      stamp.textContent = "t = " + times[scrub.value] + " s";
      if (pending) clearTimeout(pending);
      pending = setTimeout(function () {
        img.src = scrub.dataset.base + scrub.value;
      }, 120);
    });
  }
  document.documentElement.dataset.ready = "1";
})();
