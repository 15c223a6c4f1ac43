// The telemetry WebSocket, reconnecting by itself with exponential backoff (0.25 s doubling
// to 4 s, reset once a connection opens), so the page survives a daemon restart. `kick()`
// (called when a REST call gets through again) skips the rest of the wait.

export class Telemetry {
  /**
   * @param {{every?: number, onMessage: (snap: object) => void,
   *          onStatus: (up: boolean, info: string) => void}} options
   */
  constructor({ every = 2, onMessage, onStatus }) {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    this.url = `${proto}//${location.host}/ws/telemetry?every=${every}`;
    this.onMessage = onMessage;
    this.onStatus = onStatus;
    this.delay = 0.25;
    this.ws = null;
    this.timer = null;
    this.connect();
  }

  connect() {
    this.timer = null;
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (err) {
      this.retry(String(err));
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.delay = 0.25;
      this.onStatus(true, "live");
    };
    ws.onmessage = (ev) => {
      let snap;
      try { snap = JSON.parse(ev.data); } catch { return; }
      this.onMessage(snap);
    };
    ws.onclose = () => {
      if (this.ws === ws) this.retry("disconnected");
    };
    ws.onerror = () => ws.close();
  }

  /** The daemon answers again: reconnect now rather than at the end of the backoff. */
  kick() {
    if (!this.timer) return;
    clearTimeout(this.timer);
    this.connect();
  }

  retry(why) {
    if (this.timer) return;
    this.ws = null;
    const delay = this.delay;
    this.delay = Math.min(4, this.delay * 2);
    this.onStatus(false, `${why}, retrying in ${delay.toFixed(delay < 1 ? 2 : 0)} s`);
    this.timer = setTimeout(() => this.connect(), delay * 1000);
  }
}
