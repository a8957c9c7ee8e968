// Independent live view client (Foxglove's @foxglove/ws-protocol over `ws`, protobufjs): connects, lists the
// advertised channels, subscribes to the first channel whose topic ends with each suffix given, decodes one
// message of each and prints JSON.
//
//   node liveview_client.mjs ws://127.0.0.1:8765 TIMEOUT_S SUFFIX...   e.g. /image /annotations
//   node liveview_client.mjs ws://127.0.0.1:8765 SECONDS --all          subscribe to everything, count
//   node liveview_client.mjs ws://127.0.0.1:8765 SECONDS --stall        subscribe to everything, never read
//
// Output: {"channels": [{topic, encoding, schemaName, schemaEncoding}], "decoded": {suffix: {topic, schemaName,
// message}}}; exit 1 with {"error": ...} when the timeout passes first.
//
// foxglove-sdk 0.30.3 answers HTTP 400 to "foxglove.websocket.v1", the subprotocol FoxgloveClient offers by
// default; the SDK's "foxglove.sdk.v1" is offered first, which it accepts (same messages on the wire).
import wsProtocol from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [url, timeoutArg, ...suffixes] = process.argv.slice(2);
if (!url || suffixes.length === 0) {
  console.error("usage: node liveview_client.mjs URL TIMEOUT_S SUFFIX...");
  process.exit(2);
}
const timeoutMs = Number(timeoutArg) * 1000;
const all = suffixes[0] === "--all"; // a viewer that watches every channel for SECONDS: message counts per topic
const counts = {};
// A stalled viewer: once subscribed to 6 channels (or after 10 s), its socket is never read again.
const stall = suffixes[0] === "--stall";
let paused = false;
function pause() {
  if (paused) return;
  paused = true;
  ws._socket.pause();
  process.stdout.write(JSON.stringify({ stalled: true, channels: channels.size }) + "\n");
}
if (stall) setTimeout(pause, 10000);

const channels = new Map(); // id -> channel
const wanted = new Map(); // suffix -> {channel, subscriptionId}
const bySubscription = new Map(); // subscriptionId -> suffix
const decoded = {};

function decoderFor(channel) {
  if (channel.encoding === "protobuf") {
    const bytes = Buffer.from(channel.schema, "base64");
    const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(bytes));
    const type = root.lookupType(channel.schemaName);
    return (data) => {
      const msg = type.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
      return type.toObject(msg, { longs: Number, bytes: String, defaults: true });
    };
  }
  if (channel.encoding === "json") {
    return (data) => JSON.parse(new TextDecoder().decode(data));
  }
  throw new Error(`cannot decode encoding ${channel.encoding}`);
}

function finish(code, out) {
  process.stdout.write(JSON.stringify(out) + "\n");
  client.close();
  process.exit(code);
}

const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const timer = setTimeout(() => {
  if (all) finish(0, { seconds: Number(timeoutArg), counts });
  if (stall) process.exit(0);
  finish(1, {
    error: `timed out after ${timeoutArg} s`,
    channels: [...channels.values()].map((c) => c.topic),
    decoded: Object.keys(decoded),
  });
}, timeoutMs);

client.on("error", (e) => {
  clearTimeout(timer);
  finish(1, { error: String(e?.message ?? e) });
});

client.on("advertise", (newChannels) => {
  for (const channel of newChannels) {
    channels.set(channel.id, channel);
    if (all || stall) {
      bySubscription.set(client.subscribe(channel.id), channel.topic);
      if (stall && channels.size >= 6) pause();
      continue;
    }
    for (const suffix of suffixes) {
      if (!wanted.has(suffix) && channel.topic.endsWith(suffix)) {
        const subscriptionId = client.subscribe(channel.id);
        wanted.set(suffix, { channel, subscriptionId, decode: decoderFor(channel) });
        bySubscription.set(subscriptionId, suffix);
      }
    }
  }
});

client.on("message", ({ subscriptionId, data }) => {
  if (stall) return;
  if (all) {
    const topic = bySubscription.get(subscriptionId);
    counts[topic] = (counts[topic] ?? 0) + 1;
    return;
  }
  const suffix = bySubscription.get(subscriptionId);
  if (suffix === undefined || suffix in decoded) return;
  const { channel, decode } = wanted.get(suffix);
  const message = decode(data);
  const keepPixels = process.env.LIVEVIEW_CLIENT_PIXELS === "1"; // 1: the image's base64 bytes stay in the output
  if (!keepPixels && typeof message.data === "string" && channel.schemaName === "foxglove.CompressedImage") {
    // bytes as base64: keep the size and the JPEG magic, not the pixels
    const raw = Buffer.from(message.data, "base64");
    message.data = { bytes: raw.length, magic: raw.subarray(0, 3).toString("hex") };
  }
  decoded[suffix] = { topic: channel.topic, schemaName: channel.schemaName, encoding: channel.encoding, message };
  if (suffixes.every((s) => s in decoded)) {
    clearTimeout(timer);
    finish(0, {
      channels: [...channels.values()].map((c) => ({
        topic: c.topic,
        encoding: c.encoding,
        schemaName: c.schemaName,
        schemaEncoding: c.schemaEncoding,
      })),
      decoded,
    });
  }
});
