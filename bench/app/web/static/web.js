// magbench web: live refresh of the pages that change while one looks (runs, a running
// run, the approval queue, the benches).  Everything else works without this script.
"use strict";
(function () {
  var every = Number(document.body.getAttribute("data-refresh"));
  if (!every) { return; }
  var key = "magbench.refresh";
  var box = document.createElement("label");
  box.id = "refresh";
  var input = document.createElement("input");
  input.type = "checkbox";
  input.checked = window.localStorage.getItem(key) !== "off";
  box.appendChild(input);
  box.appendChild(document.createTextNode(" refresh every " + every + " s"));
  var header = document.querySelector("header");
  if (header) { header.appendChild(box); }
  input.addEventListener("change", function () {
    window.localStorage.setItem(key, input.checked ? "on" : "off");
  });
  window.setInterval(function () {
    if (input.checked && document.visibilityState === "visible") { window.location.reload(); }
  }, every * 1000);
})();
