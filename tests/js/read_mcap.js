// Reads a streamcap MCAP recording with the TypeScript @mcap/core reader (not streamcap's own
// code): prints JSON with the profile, schemas (name, encoding), topics with message counts, and
// the first BodyFrame decoded by protobufjs from the descriptor set stored in the file.
// Usage: node read_mcap.js <file.mcap>   (NODE_PATH must hold @mcap/core, fzstd, protobufjs)
"use strict";
const fs = require("fs/promises");
const { McapIndexedReader } = require("@mcap/core");
const fzstd = require("fzstd");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

async function main(path) {
  const fh = await fs.open(path, "r");
  const size = (await fh.stat()).size;
  const readable = {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buf = Buffer.alloc(Number(length));
      await fh.read(buf, 0, Number(length), Number(offset));
      return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
    },
  };
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: { zstd: (data, decompressedSize) => fzstd.decompress(data, new Uint8Array(Number(decompressedSize))) },
  });
  const schemas = {};
  for (const [id, s] of reader.schemasById) schemas[id] = { name: s.name, encoding: s.encoding };
  const topics = {};
  const counts = {};
  for (const [id, ch] of reader.channelsById) {
    topics[ch.topic] = { schema: schemas[ch.schemaId].name, encoding: ch.messageEncoding };
    counts[ch.topic] = 0;
  }
  let firstBody = null;
  let bodyType = null;
  for await (const msg of reader.readMessages()) {
    const ch = reader.channelsById.get(msg.channelId);
    counts[ch.topic] += 1;
    if (schemas[ch.schemaId].name === "streamcap.v1.BodyFrame" && firstBody === null) {
      if (bodyType === null) {
        const fds = descriptor.FileDescriptorSet.decode(reader.schemasById.get(ch.schemaId).data);
        bodyType = protobuf.Root.fromDescriptor(fds).lookupType("streamcap.v1.BodyFrame");
      }
      const m = bodyType.toObject(bodyType.decode(msg.data), { longs: Number, enums: Number, defaults: true });
      firstBody = { trackId: m.track_id, frameIndex: m.frame_index, keypoints3d: m.keypoints3d.length, status: m.quality.status };
    }
  }
  await fh.close();
  const compression = [...new Set(reader.chunkIndexes.map((c) => c.compression))];
  console.log(JSON.stringify({ profile: reader.header.profile, library: reader.header.library, compression, topics, counts, firstBody }));
}

main(process.argv[2]).catch((e) => { console.error(String(e && e.stack || e)); process.exit(1); });
