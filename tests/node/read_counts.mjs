// Independent MCAP reader (Foxglove's TypeScript SDK): prints message counts per channel topic as JSON.
//
//   node read_counts.mjs FILE            indexed read: needs a finished file (summary + chunk indexes)
//   node read_counts.mjs --stream FILE   front-to-back read: also works on a truncated file
//
// Output: {"reader": "indexed"|"stream", "finished": bool, "counts": {topic: n}, "schemas": {topic: name}}
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import { open, readFile } from "node:fs/promises";

function bump(counts, topic) {
  counts[topic] = (counts[topic] ?? 0) + 1;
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
    for (const channel of reader.channelsById.values()) {
      schemas[channel.topic] = reader.schemasById.get(channel.schemaId)?.name ?? null;
    }
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      bump(counts, reader.channelsById.get(message.channelId).topic);
    }
    return { reader: "indexed", finished: true, counts, schemas };
  } finally {
    await handle.close();
  }
}

async function readStream(path, decompressHandlers) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(await readFile(path));
  const channels = new Map();
  const schemaNames = new Map();
  const counts = {};
  const schemas = {};
  for (let record; (record = reader.nextRecord()); ) {
    if (record.type === "Schema") {
      schemaNames.set(record.id, record.name);
    } else if (record.type === "Channel") {
      channels.set(record.id, record.topic);
      schemas[record.topic] = schemaNames.get(record.schemaId) ?? null;
    } else if (record.type === "Message") {
      bump(counts, channels.get(record.channelId));
    }
  }
  return { reader: "stream", finished: reader.done(), counts, schemas };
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
