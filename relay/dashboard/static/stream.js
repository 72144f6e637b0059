// One subscription to the relay's WebSocket stream (subscriber-api.md section 2):
// hello, frames, status and pong messages; reconnects by itself with a jittered
// backoff of 0.5 s doubling to 2 s; pings every second to estimate the clock offset.

const BACKOFF_MIN = 0.5;
const BACKOFF_MAX = 2.0;
const PING_EVERY_MS = 1000;
const OFFSET_SAMPLES = 16;

/** The stream URL for a query string, next to the page (works behind a path prefix). */
export function streamUrl(query) {
  const url = new URL("stream", window.location.href);
  url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  url.search = query;
  return url.toString();
}

/**
 * Clock offset between this page and the relay, from ping/pong round trips.
 * offset = local clock - relay clock, taken from the round trip with the smallest RTT
 * among the last samples (its midpoint is the best bound on when the relay answered).
 */
export class ClockOffset {
  constructor() {
    this.samples = [];
  }

  add(sentLocal, relayT, receivedLocal) {
    const rtt = receivedLocal - sentLocal;
    if (!(rtt >= 0) || !Number.isFinite(relayT)) return;
    this.samples.push({ rtt, offset: (sentLocal + receivedLocal) / 2 - relayT });
    if (this.samples.length > OFFSET_SAMPLES) this.samples.shift();
  }

  reset() {
    this.samples = [];
  }

  get known() {
    return this.samples.length > 0;
  }

  get best() {
    let best = null;
    for (const s of this.samples) if (best === null || s.rtt < best.rtt) best = s;
    return best;
  }

  /** Seconds to subtract from a local time to get relay time; null before any pong. */
  get offset() {
    const b = this.best;
    return b === null ? null : b.offset;
  }

  get rtt() {
    const b = this.best;
    return b === null ? null : b.rtt;
  }
}

export class RelaySocket {
  /**
   * @param {string} query the subscription options, e.g. "coords=gltf&fields=position"
   * @param {object} handlers onHello(hello), onFrame(frame, receivedLocal), onStatus(msg),
   *   onConnection(state, detail) with state "connecting" | "open" | "reconnecting",
   *   onRefused(info) when the socket closes before any hello.
   */
  constructor(query, handlers) {
    this.query = query;
    this.handlers = handlers;
    this.ws = null;
    this.clock = new ClockOffset();
    this.attempt = 0;
    this.everOpened = false;
    this.gotHello = false;
    this.timer = null;
    this.pingTimer = null;
    this.closed = false;
    this.connection = "connecting";
    this.retryAt = null;
  }

  get url() {
    return streamUrl(this.query);
  }

  start() {
    this.closed = false;
    this._connect();
  }

  /** Resubscribe with new options: close this socket and open one with the new query. */
  setQuery(query) {
    this.query = query;
    this.attempt = 0;
    this.everOpened = false; // a new subscription connects, it does not reconnect
    this.closed = false;
    this._drop();
    this._connect();
  }

  stop() {
    this.closed = true;
    this._drop();
  }

  _drop() {
    clearTimeout(this.timer);
    clearInterval(this.pingTimer);
    this.timer = null;
    this.pingTimer = null;
    if (this.ws !== null) {
      const ws = this.ws;
      this.ws = null;
      ws.onopen = ws.onmessage = ws.onclose = ws.onerror = null;
      try {
        ws.close(1000, "resubscribe");
      } catch {
        // already closing
      }
    }
  }

  _setConnection(state, detail) {
    this.connection = state;
    if (this.handlers.onConnection) this.handlers.onConnection(state, detail);
  }

  _connect() {
    this.gotHello = false;
    this.clock.reset();
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (err) {
      this._scheduleRetry(String(err));
      return;
    }
    this.ws = ws;
    this._setConnection(this.everOpened ? "reconnecting" : "connecting", { attempt: this.attempt });
    ws.onopen = () => {
      this._ping();
      this.pingTimer = setInterval(() => this._ping(), PING_EVERY_MS);
    };
    ws.onmessage = (event) => this._message(event);
    ws.onerror = () => {
      // onclose follows with the code; nothing else to do here
    };
    ws.onclose = (event) => {
      const hadHello = this.gotHello;
      clearInterval(this.pingTimer);
      this.pingTimer = null;
      this.ws = null;
      if (!hadHello && this.handlers.onRefused) {
        this.handlers.onRefused({ code: event.code, reason: event.reason, url: this.url });
      }
      if (!this.closed) this._scheduleRetry(event.reason || `closed (${event.code})`);
    };
  }

  _scheduleRetry(reason) {
    const base = Math.min(BACKOFF_MAX, BACKOFF_MIN * 2 ** this.attempt);
    const delay = Math.min(BACKOFF_MAX, base * (0.75 + 0.5 * Math.random()));
    this.attempt += 1;
    this.retryAt = performance.now() + delay * 1000;
    this._setConnection("reconnecting", { attempt: this.attempt, delay, reason, everOpened: this.everOpened });
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this._connect(), delay * 1000);
  }

  _ping() {
    if (this.ws === null || this.ws.readyState !== WebSocket.OPEN) return;
    this.ws.send(JSON.stringify({ type: "ping", t: Date.now() / 1000 }));
  }

  _message(event) {
    const now = Date.now() / 1000;
    if (typeof event.data !== "string") return; // json is text; anything else is not ours
    let msg;
    try {
      msg = JSON.parse(event.data);
    } catch {
      return;
    }
    switch (msg.type) {
      case "frame":
        if (this.handlers.onFrame) this.handlers.onFrame(msg, now);
        break;
      case "hello":
        this.gotHello = true;
        this.everOpened = true;
        this.attempt = 0;
        // The hello first: it says what state the source is in before "open" is shown.
        if (this.handlers.onHello) this.handlers.onHello(msg);
        this._setConnection("open", {});
        break;
      case "status":
        if (this.handlers.onStatus) this.handlers.onStatus(msg);
        break;
      case "pong":
        this.clock.add(Number(msg.t), Number(msg.relay_t), now);
        break;
      default:
        if (this.handlers.onOther) this.handlers.onOther(msg);
    }
  }
}
