// A small time plot on a canvas: one component of one bone over the last seconds.

const MAX_POINTS = 30 * 130;

export class TimePlot {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.t = [];
    this.v = [];
    this.seconds = 10;
    this.label = "";
    this.dirty = true;
  }

  clear(label) {
    this.t = [];
    this.v = [];
    if (label !== undefined) this.label = label;
    this.dirty = true;
  }

  add(t, value) {
    if (!Number.isFinite(value)) return;
    this.t.push(t);
    this.v.push(value);
    if (this.t.length > MAX_POINTS) {
      this.t.splice(0, this.t.length - MAX_POINTS);
      this.v.splice(0, this.v.length - MAX_POINTS);
    }
    this.dirty = true;
  }

  get points() {
    return this.t.length;
  }

  draw(now) {
    const { ctx, canvas } = this;
    const w = canvas.width;
    const h = canvas.height;
    ctx.fillStyle = "#0d1218";
    ctx.fillRect(0, 0, w, h);
    const t0 = now - this.seconds;
    let first = 0;
    while (first < this.t.length && this.t[first] < t0) first += 1;
    let lo = Infinity;
    let hi = -Infinity;
    for (let i = first; i < this.v.length; i++) {
      lo = Math.min(lo, this.v[i]);
      hi = Math.max(hi, this.v[i]);
    }
    ctx.strokeStyle = "#27313f";
    ctx.lineWidth = 1;
    for (let s = 0; s <= this.seconds; s += this.seconds <= 10 ? 1 : 5) {
      const x = w - (s / this.seconds) * w;
      ctx.beginPath();
      ctx.moveTo(x, 0);
      ctx.lineTo(x, h);
      ctx.stroke();
    }
    ctx.fillStyle = "#8da2b8";
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillText(this.label, 6, 13);
    if (!(hi >= lo)) {
      ctx.fillText("waiting for data", w / 2 - 40, h / 2);
      return;
    }
    if (hi - lo < 1e-3) {
      hi += 5e-4;
      lo -= 5e-4;
    }
    const pad = (hi - lo) * 0.1;
    hi += pad;
    lo -= pad;
    const y = (v) => h - ((v - lo) / (hi - lo)) * h;
    ctx.fillText(hi.toFixed(3), w - 48, 13);
    ctx.fillText(lo.toFixed(3), w - 48, h - 4);
    if (lo < 0 && hi > 0) {
      ctx.strokeStyle = "#3a4758";
      ctx.beginPath();
      ctx.moveTo(0, y(0));
      ctx.lineTo(w, y(0));
      ctx.stroke();
    }
    ctx.strokeStyle = "#5ab0ff";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    for (let i = first; i < this.t.length; i++) {
      const x = w - ((now - this.t[i]) / this.seconds) * w;
      if (i === first) ctx.moveTo(x, y(this.v[i]));
      else ctx.lineTo(x, y(this.v[i]));
    }
    ctx.stroke();
    this.dirty = false;
  }
}
