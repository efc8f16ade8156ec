// node --test: the event-stream parser against the HTML standard's format.
import { test } from "node:test";
import assert from "node:assert/strict";
import { SseParser } from "../src/sse.js";

function parse(chunks) {
  const out = [];
  const p = new SseParser((name, data) => out.push([name, data]));
  for (const c of chunks) p.push(c);
  return out;
}

test("named events, split anywhere, with comments and CRLF", () => {
  const text = ": keep-alive\r\nevent: frame\r\ndata: {\"sequence\":1}\r\n\r\nevent:end\ndata:{\"state\":\"closed\"}\n\n";
  const whole = parse([text]);
  assert.deepEqual(whole, [["frame", "{\"sequence\":1}"], ["end", "{\"state\":\"closed\"}"]]);
  // Every split point gives the same events (a chunk may end inside CRLF).
  for (let i = 1; i < text.length; i++) assert.deepEqual(parse([text.slice(0, i), text.slice(i)]), whole);
});

test("multi-line data joins with newlines; an event without data is not dispatched", () => {
  assert.deepEqual(parse(["data: a\ndata: b\n\nevent: x\n\n"]), [["message", "a\nb"]]);
});

test("an incomplete event waits for its blank line", () => {
  assert.deepEqual(parse(["event: frame\ndata: 1\n"]), []);
});
