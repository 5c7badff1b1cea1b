// The last 60 s of what a clinician or an engineer watches, from the telemetry frames: clearance
// and TCP error per arm, the coil current, the insertion length, the control loops' periods.
// uPlot (from the npm registry) draws them; they are redrawn twice a second, not per frame.
import uPlot from "uplot";

const WINDOW_S = 60;
const REDRAW_MS = 500;
const ARM_COLOURS = { ur10: "#ff9f43", ur5: "#54a0ff" };

// each plot: its title, unit, and the series it reads from a frame (name → value or null)
const PLOTS = [
  { id: "clearance", title: "clearance", unit: "mm", perArm: (a) => a.min_clearance_mm },
  { id: "tcp-error", title: "TCP error", unit: "mm", perArm: (a) => (a.planner ? a.planner.position_error_mm : null) },
  { id: "loop-period", title: "loop period", unit: "ms", perArm: (a) => (a.loop ? a.loop.last_period_ms : null) },
  { id: "coil-current", title: "coil current", unit: "A", series: { current: (f) => f.catheter && f.catheter.coil_current_a } },
  { id: "insertion", title: "insertion length", unit: "mm",
    series: { length: (f) => f.catheter && f.catheter.insertion_length_mm } },
];

export class Plots {
  constructor(container) {
    this.container = container;
    this.plots = new Map();
    this.times = [];
    this.columns = new Map();  // plot id → series name → values
    this.lastDraw = 0;
    this.samples = 0;
    this.redraws = 0;
  }

  build(frame) {
    for (const spec of PLOTS) {
      const names = spec.perArm ? frame.arms.map((a) => a.name) : Object.keys(spec.series);
      const box = document.createElement("div");
      box.className = "plot";
      box.id = `plot-${spec.id}`;
      this.container.appendChild(box);
      const options = {
        title: `${spec.title} (${spec.unit})`, width: 300, height: 140, legend: { show: true },
        scales: { x: { time: true } }, axes: [{ stroke: "#9fb3c8", grid: { stroke: "#222a33" } },
                                               { stroke: "#9fb3c8", grid: { stroke: "#222a33" }, size: 50 }],
        series: [{}, ...names.map((n) => ({ label: n, stroke: ARM_COLOURS[n] || "#7bed9f", width: 1.5, spanGaps: false }))],
      };
      const plot = new uPlot(options, [[], ...names.map(() => [])], box);
      this.plots.set(spec.id, { spec, names, plot });
      this.columns.set(spec.id, new Map(names.map((n) => [n, []])));
    }
  }

  update(frame) {
    if (!frame.arms) return;
    if (!this.plots.size) this.build(frame);
    const t = (frame.stamp_wall_s ?? Date.now() / 1000);
    this.times.push(t);
    for (const { spec, names } of this.plots.values()) {
      const columns = this.columns.get(spec.id);
      for (const name of names) {
        let value = null;
        if (spec.perArm) {
          const arm = frame.arms.find((a) => a.name === name);
          value = arm ? spec.perArm(arm) : null;
        } else value = spec.series[name](frame);
        columns.get(name).push(value === undefined ? null : value);
      }
    }
    while (this.times.length && this.times[0] < t - WINDOW_S) {
      this.times.shift();
      for (const columns of this.columns.values()) for (const values of columns.values()) values.shift();
    }
    this.samples += 1;
    const now = performance.now();
    if (now - this.lastDraw >= REDRAW_MS) { this.lastDraw = now; this.draw(); }
  }

  draw() {
    for (const { spec, names, plot } of this.plots.values()) {
      const columns = this.columns.get(spec.id);
      plot.setData([this.times.slice(), ...names.map((n) => columns.get(n).slice())]);
    }
    this.redraws += 1;
  }

  describe() {  // for the tests: per plot, per series, the latest value and how many points
    const out = {};
    for (const { spec, names } of this.plots.values()) {
      const columns = this.columns.get(spec.id);
      out[spec.id] = Object.fromEntries(names.map((n) => {
        const values = columns.get(n);
        return [n, { points: values.length, last: values[values.length - 1] ?? null }];
      }));
    }
    return { window_s: this.times.length ? this.times[this.times.length - 1] - this.times[0] : 0, samples: this.samples,
             redraws: this.redraws, plots: out };
  }
}
