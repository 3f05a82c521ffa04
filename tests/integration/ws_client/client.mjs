// Connect to a Foxglove WebSocket server with the official client, subscribe to the
// given topics and print one JSON line per event: serverInfo, advertise (per wanted
// channel) and message (payload base64). Exits 0 once every topic delivered COUNT
// messages, 2 on timeout, 3 on a connection error.
//
//   node client.mjs ws://127.0.0.1:8765 /tf,/jackal0/lidar/points 3 20000
import pkg from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = pkg;
const [url, topicList, countArg, timeoutArg] = process.argv.slice(2);
const wanted = new Set(topicList.split(","));
const count = Number(countArg ?? 3);
const print = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");
// Exit once everything printed has reached the pipe (a large cloud takes several writes).
const finish = (code) => process.stdout.write("", () => process.exit(code));

// foxglove-sdk servers speak "foxglove.sdk.v1"; offer it beside the client's own.
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const subscriptions = new Map();
const received = new Map();

const done = () => [...wanted].every((t) => (received.get(t) ?? 0) >= count);

client.on("serverInfo", (info) => print({ op: "serverInfo", name: info.name, capabilities: info.capabilities }));
client.on("time", (t) => print({ op: "time", timestamp: String(t.timestamp) }));
client.on("advertise", (channels) => {
  for (const ch of channels) {
    if (!wanted.has(ch.topic) || [...subscriptions.values()].some((c) => c.topic === ch.topic)) continue;
    subscriptions.set(client.subscribe(ch.id), ch);
    print({ op: "advertise", topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName,
            schemaEncoding: ch.schemaEncoding ?? null, schema: ch.schema });
  }
});
// foxglove-sdk's server sends an advertisement before it records the channel as advertised
// to this client; a subscription that arrives in between is refused with "Unknown channel
// ID: N" and never served. Subscribe again when that happens.
client.on("status", (status) => {
  const lost = /Unknown channel ID: (\d+)/.exec(status.message ?? "");
  if (!lost) return;
  for (const [subId, ch] of subscriptions) {
    if (ch.id !== Number(lost[1])) continue;
    subscriptions.delete(subId);
    print({ op: "resubscribe", topic: ch.topic });
    setTimeout(() => subscriptions.set(client.subscribe(ch.id), ch), 50);
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const ch = subscriptions.get(subscriptionId);
  if (!ch || (received.get(ch.topic) ?? 0) >= count) return;
  received.set(ch.topic, (received.get(ch.topic) ?? 0) + 1);
  const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
  print({ op: "message", topic: ch.topic, timestamp: String(timestamp), data: bytes.toString("base64") });
  if (done()) {
    client.close();
    finish(0);
  }
});
client.on("error", (err) => {
  print({ op: "error", message: String(err?.message ?? err) });
  finish(3);
});
setTimeout(() => {
  print({ op: "timeout", received: Object.fromEntries(received) });
  finish(2);
}, Number(timeoutArg ?? 20000));
