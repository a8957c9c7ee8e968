// Independent MCAP reader (Foxglove's TypeScript SDK): prints message counts per channel topic as JSON.
//
//   node read_counts.mjs FILE            indexed read: needs a finished file (summary + chunk indexes)
//   node read_counts.mjs --stream FILE   front-to-back read: also works on a truncated file
//
// Output: {"reader": "indexed"|"stream", "finished": bool, "counts": {topic: n}, "schemas": {topic: name},
//          "encodings": {topic: [schema encoding, message encoding]}, "decoded": {topic: first message}}
// "decoded" holds the first message of each protobuf channel, decoded with protobufjs from the file's own
// FileDescriptorSet (bytes fields as {bytes: length, magic: first 3 bytes in hex}).
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import { open, readFile } from "node:fs/promises";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

function bump(counts, topic) {
  counts[topic] = (counts[topic] ?? 0) + 1;
}

function summarizeBytes(value) {
  if (value instanceof Uint8Array) {
    return { bytes: value.length, magic: Buffer.from(value.subarray(0, 3)).toString("hex") };
  }
  if (Array.isArray(value)) return value.map(summarizeBytes);
  if (value && typeof value === "object") {
    return Object.fromEntries(Object.entries(value).map(([k, v]) => [k, summarizeBytes(v)]));
  }
  return value;
}

// The first message of each protobuf channel, decoded: channel {topic, messageEncoding}, schema {name,
// encoding, data}.
function decodeFirst(decoded, channel, schema, data) {
  if (channel.messageEncoding !== "protobuf" || channel.topic in decoded) return;
  if (schema?.encoding !== "protobuf") throw new Error(`${channel.topic}: protobuf message without a protobuf schema`);
  const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
  const type = root.lookupType(schema.name);
  const message = type.toObject(type.decode(data), { longs: Number, defaults: true });
  decoded[channel.topic] = summarizeBytes(message);
}

async function readIndexed(path, decompressHandlers) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
    const counts = {};
    const schemas = {};
    const encodings = {};
    const decoded = {};
    for (const channel of reader.channelsById.values()) {
      const schema = reader.schemasById.get(channel.schemaId);
      schemas[channel.topic] = schema?.name ?? null;
      encodings[channel.topic] = [schema?.encoding ?? null, channel.messageEncoding];
    }
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      const channel = reader.channelsById.get(message.channelId);
      bump(counts, channel.topic);
      decodeFirst(decoded, channel, reader.schemasById.get(channel.schemaId), message.data);
    }
    return { reader: "indexed", finished: true, counts, schemas, encodings, decoded };
  } finally {
    await handle.close();
  }
}

async function readStream(path, decompressHandlers) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(await readFile(path));
  const channels = new Map();
  const schemasById = new Map();
  const counts = {};
  const schemas = {};
  const encodings = {};
  const decoded = {};
  for (let record; (record = reader.nextRecord()); ) {
    if (record.type === "Schema") {
      schemasById.set(record.id, record);
    } else if (record.type === "Channel") {
      channels.set(record.id, record);
      const schema = schemasById.get(record.schemaId);
      schemas[record.topic] = schema?.name ?? null;
      encodings[record.topic] = [schema?.encoding ?? null, record.messageEncoding];
    } else if (record.type === "Message") {
      const channel = channels.get(record.channelId);
      bump(counts, channel.topic);
      decodeFirst(decoded, channel, schemasById.get(channel.schemaId), record.data);
    }
  }
  return { reader: "stream", finished: reader.done(), counts, schemas, encodings, decoded };
}

const args = process.argv.slice(2);
const stream = args[0] === "--stream";
const path = stream ? args[1] : args[0];
if (!path) {
  console.error("usage: node read_counts.mjs [--stream] FILE");
  process.exit(2);
}
const decompressHandlers = await loadDecompressHandlers();
const result = stream ? await readStream(path, decompressHandlers) : await readIndexed(path, decompressHandlers);
console.log(JSON.stringify(result));
