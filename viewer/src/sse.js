// Server-sent events read through `fetch`, because `EventSource` cannot send an
// `Authorization` header (and a secret in the URL would reach logs). Parses the
// text/event-stream format of the HTML standard: `event:` and `data:` fields, comments,
// a blank line dispatching the event.

/** Feeds text chunks; calls `onEvent(name, data)` for each complete event. */
export class SseParser {
  constructor(onEvent) {
    this.onEvent = onEvent;
    this.buffer = "";
    this.name = "";
    this.data = [];
  }

  push(chunk) {
    this.buffer += chunk;
    for (;;) {
      const m = /\r\n|\r|\n/.exec(this.buffer);
      // A lone trailing CR may be the first half of CRLF: wait for more.
      if (!m || (m[0] === "\r" && m.index === this.buffer.length - 1)) return;
      const line = this.buffer.slice(0, m.index);
      this.buffer = this.buffer.slice(m.index + m[0].length);
      this.line(line);
    }
  }

  line(line) {
    if (line === "") {
      if (this.data.length) this.onEvent(this.name || "message", this.data.join("\n"));
      this.name = "";
      this.data = [];
      return;
    }
    if (line.startsWith(":")) return;
    const i = line.indexOf(":");
    const field = i < 0 ? line : line.slice(0, i);
    let value = i < 0 ? "" : line.slice(i + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "event") this.name = value;
    else if (field === "data") this.data.push(value);
  }
}

/**
 * Reads the event stream of `response` until it ends or `signal` aborts, calling
 * `onEvent(name, parsedJson)`.
 */
export async function readEvents(response, onEvent, signal) {
  const parser = new SseParser((name, data) => {
    let value;
    try {
      value = JSON.parse(data);
    } catch {
      value = data;
    }
    onEvent(name, value);
  });
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  const stop = () => reader.cancel().catch(() => {});
  signal?.addEventListener("abort", stop, { once: true });
  try {
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      parser.push(value);
    }
  } finally {
    signal?.removeEventListener("abort", stop);
  }
}
