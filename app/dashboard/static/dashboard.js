/* hpinn dashboard: plots (Plotly, served by the service from the plotly wheel) and live job
 * progress. No inline scripts: page data comes from <script type="application/json"> blocks. */
(function () {
  "use strict";

  var CONFIG = { responsive: true, displaylogo: false };

  function data(id) {
    var el = document.getElementById(id);
    return el ? JSON.parse(el.textContent) : null;
  }

  function layout(title, xtitle, ytitle, extra) {
    var base = {
      title: { text: title, font: { size: 14 } },
      margin: { l: 60, r: 20, t: 40, b: 45 },
      xaxis: { title: { text: xtitle } },
      yaxis: { title: { text: ytitle } },
      legend: { orientation: "h", y: -0.25 },
      height: 320
    };
    return Object.assign(base, extra || {});
  }

  function plot(id, traces, lay) {
    var el = document.getElementById(id);
    if (!el) { return; }
    window.Plotly.newPlot(el, traces, lay, CONFIG);
  }

  /* A date axis that shows at least one bucket around a lone point (Plotly would otherwise
   * zoom a single timestamp to milliseconds). */
  function dateAxis(title, xs, spanMs) {
    var axis = { title: { text: title }, type: "date" };
    var times = xs.map(function (x) { return Date.parse(x); }).filter(isFinite);
    if (times.length) {
      var lo = Math.min.apply(null, times), hi = Math.max.apply(null, times);
      if (hi - lo < spanMs) {
        axis.range = [new Date(lo - spanMs).toISOString(), new Date(hi + spanMs).toISOString()];
      }
    }
    return axis;
  }

  /* ---- overview ---- */
  function overview(series) {
    var holder = document.getElementById("overview-plots");
    var span = holder && holder.getAttribute("data-bucket") === "hour" ? 3600e3 : 86400e3;
    var xaxis = dateAxis("time (UTC)", series.map(function (p) { return p.bucket; }), span);
    var models = [];
    series.forEach(function (p) { if (models.indexOf(p.model) < 0) { models.push(p.model); } });
    function traces(field, suffix) {
      return models.map(function (m) {
        var pts = series.filter(function (p) { return p.model === m && p[field] !== null; });
        return {
          x: pts.map(function (p) { return p.bucket; }),
          y: pts.map(function (p) { return p[field]; }),
          name: m + (suffix || ""), type: "scatter", mode: "lines+markers"
        };
      });
    }
    plot("plot-runs", traces("runs"), layout("Runs", "", "runs", { xaxis: xaxis }));
    plot("plot-latency", traces("latency_p50_ms", " p50").concat(
      traces("latency_p99_ms", " p99").map(function (t) { t.line = { dash: "dot" }; return t; })),
      layout("Latency p50 / p99", "", "ms", {
        xaxis: xaxis, yaxis: { title: { text: "ms (log scale)" }, type: "log" }
      }));
    plot("plot-exceeded", traces("exceeded_windows"),
      layout("Windows over a drive limit", "", "windows", { xaxis: xaxis }));
    plot("plot-rmse", traces("hoist_rmse", " hoist").concat(traces("crowd_rmse", " crowd")),
      layout("Residual RMSE (measured windows)", "", "N", { xaxis: xaxis }));
    plot("plot-r2", traces("hoist_r2", " hoist").concat(traces("crowd_r2", " crowd")),
      layout("Residual R²", "", "R²", { xaxis: xaxis }));
  }

  /* ---- run detail ---- */
  function line(x, y, name, extra) {
    return Object.assign({ x: x, y: y, name: name, type: "scatter", mode: "lines" }, extra || {});
  }

  function forcePlot(id, w, channel, label) {
    var t = w.t, traces = [], shapes = [];
    if (w.series[channel]) { traces.push(line(t, w.series[channel], "predicted")); }
    if (w.measured[channel]) {
      traces.push(line(t, w.measured[channel], "measured"));
      traces.push(line(t, w.residual[channel], "residual", { line: { dash: "dot" } }));
    }
    var limit = w.limits[channel];
    if (limit !== undefined) {
      [limit, -limit].forEach(function (v) {
        shapes.push({ type: "line", xref: "paper", x0: 0, x1: 1, y0: v, y1: v,
          line: { color: "#c0392b", dash: "dash", width: 1 } });
      });
      var idx = w.exceeded[channel] || [];
      if (idx.length) {
        traces.push({
          x: idx.map(function (i) { return t[i]; }),
          y: idx.map(function (i) { return w.series[channel][i]; }),
          name: "over the limit (" + idx.length + ")", type: "scatter", mode: "markers",
          marker: { color: "#c0392b", size: 5 }
        });
      }
    }
    plot(id, traces, layout(label + (limit !== undefined ? " (limit ±" + limit.toExponential(3) + " N)" : ""),
      "t (s)", "N", { shapes: shapes }));
  }

  function run(w) {
    var t = w.t;
    forcePlot("plot-hoist", w, "hoist_force", "Hoist force");
    forcePlot("plot-crowd", w, "crowd_force", "Crowd force");
    var res = [];
    if (w.series.tangential_resistance) { res.push(line(t, w.series.tangential_resistance, "tangential F_t")); }
    if (w.series.normal_resistance) { res.push(line(t, w.series.normal_resistance, "normal F_n")); }
    plot("plot-resistance", res, layout("Digging resistances", "t (s)", "N"));
    plot("plot-mass", w.series.loaded_mass ? [line(t, w.series.loaded_mass, "loaded mass")] : [],
      layout("Loaded mass", "t (s)", "kg"));
    var en = [];
    if (w.series.kinetic_energy) { en.push(line(t, w.series.kinetic_energy, "kinetic")); }
    if (w.series.potential_energy) { en.push(line(t, w.series.potential_energy, "potential")); }
    plot("plot-energy", en, layout("Energy", "t (s)", "J"));
    var tip = [];
    if (w.pile) {
      tip.push(line(w.pile.x, w.pile.y, "pile surface (tip y + depth)", { line: { color: "#a0785a", width: 3 } }));
    }
    if (w.tip) { tip.push(line(w.tip.x, w.tip.y, "dipper tip path", { line: { color: "#1f5fa8" } })); }
    plot("plot-tip", tip, layout("Dipper tip path (x–y)", "x (m)", "y (m)",
      { yaxis: { title: { text: "y (m)" }, scaleanchor: "x" } }));
  }

  /* ---- training jobs ---- */
  var curves = {};

  function fmt(v) {
    if (v === null || v === undefined || !isFinite(v)) { return "–"; }
    return Number(v).toPrecision(4).replace(/\.?0+(e|$)/, "$1");
  }

  function updateJobs(items) {
    items.forEach(function (j) {
      var row = document.getElementById("job-" + j.id);
      if (row) {
        var status = row.querySelector('[data-col="status"] .pill');
        status.textContent = j.status + (j.cancel_requested && !j.final ? " (stopping)" : "");
        status.className = "pill " + j.status;
        row.querySelector('[data-col="epoch"]').textContent =
          (j.epoch === null ? "–" : j.epoch) + (j.epochs ? " / " + j.epochs : "");
        row.querySelector('[data-col="loss"]').textContent = fmt(j.loss.total);
        row.querySelector('[data-col="validation"]').textContent = fmt(j.validation.score);
        row.querySelector('[data-col="result"]').textContent = j.result || j.error || "–";
        var button = row.querySelector("button");
        if (button && j.final) { button.disabled = true; }
      }
      if (j.status === "running" && j.epoch !== null && j.loss.total !== undefined) {
        var c = curves[j.id] || (curves[j.id] = { epochs: [], loss: [], val: [] });
        if (j.history && j.history.length) {
          /* the stored per-epoch history is the whole curve; the live record tops it up */
          c.epochs = []; c.loss = []; c.val = [];
          j.history.forEach(function (h) {
            if (h.loss && h.loss.total !== undefined) {
              c.epochs.push(h.epoch); c.loss.push(h.loss.total);
              c.val.push(!h.validation || h.validation.loss_total === undefined ? null : h.validation.loss_total);
            }
          });
        }
        if (c.epochs.indexOf(j.epoch) < 0) {
          c.epochs.push(j.epoch); c.loss.push(j.loss.total);
          c.val.push(j.validation.loss_total === undefined ? null : j.validation.loss_total);
        }
      }
    });
    var traces = [];
    Object.keys(curves).forEach(function (id) {
      var c = curves[id];
      traces.push(line(c.epochs, c.loss, id.slice(0, 8) + " training", { mode: "lines+markers" }));
      traces.push(line(c.epochs, c.val, id.slice(0, 8) + " validation", { mode: "lines+markers" }));
    });
    var el = document.getElementById("plot-loss");
    if (el) { window.Plotly.react(el, traces, layout("Loss", "epoch", "loss", { yaxis: { type: "log", title: { text: "loss" } } }), CONFIG); }
  }

  function pollJobs() {
    fetch("/dashboard/api/jobs", { credentials: "same-origin", headers: { Accept: "application/json" } })
      .then(function (r) {
        if (r.redirected || !r.ok) { window.location.reload(); throw new Error("session ended"); }
        return r.json();
      })
      .then(function (body) {
        updateJobs(body.items);
        var note = document.getElementById("jobs-updated");
        if (note) { note.textContent = body.total + " jobs · updated " + new Date().toLocaleTimeString(); }
        window.setTimeout(pollJobs, 2000);
      })
      .catch(function () { /* reloading or offline: stop polling */ });
  }

  /* ---- model health ---- */
  function health(h) {
    h.rows.forEach(function (r, i) {
      var traces = [
        line(r.days, r.hoist_rmse, "hoist daily", { mode: "lines+markers" }),
        line(r.days, r.crowd_rmse, "crowd daily", { mode: "lines+markers" })
      ];
      var shapes = [];
      [[r.hoist_reference, "#1f77b4"], [r.crowd_reference, "#ff7f0e"]].forEach(function (p) {
        if (p[0] === null) { return; }
        shapes.push({ type: "line", xref: "paper", x0: 0, x1: 1, y0: p[0], y1: p[0], line: { color: p[1], dash: "dot", width: 1 } });
        shapes.push({ type: "line", xref: "paper", x0: 0, x1: 1, y0: p[0] * h.multiple, y1: p[0] * h.multiple, line: { color: p[1], dash: "dash", width: 1 } });
      });
      plot("health-" + i, traces, layout("Daily residual RMSE (dotted: validation, dashed: " + h.multiple + " × validation)", "", "N", { shapes: shapes, xaxis: dateAxis("day (UTC)", r.days, 86400e3) }));
    });
  }

  document.addEventListener("DOMContentLoaded", function () {
    var o = data("overview-data"); if (o) { overview(o); }
    var w = data("run-data"); if (w) { run(w); }
    var h = data("health-data"); if (h) { health(h); }
    if (document.getElementById("jobs-table")) { pollJobs(); }
  });
}());
