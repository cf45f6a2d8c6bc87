"""A reader that is not ours: TypeScript @mcap/core (+ @mcap/support's protobuf decoding) in node.

Skips unless `node` is on PATH and @mcap/core and @mcap/support resolve from NODE_PATH or from
$STREAMCAP_NODE_MODULES. Set-up: `npm install --prefix DIR @mcap/core@2 @mcap/support@1` and
`STREAMCAP_NODE_MODULES=DIR/node_modules`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from streamcap.io import recording as rec
from test_recording import _write_session

NODE_SCRIPT = r"""
const fs = require("fs");
const { McapIndexedReader } = require("@mcap/core");
const { loadDecompressHandlers, protobufFromBinaryDescriptor } = require("@mcap/support");

async function main(path) {
  const fd = fs.openSync(path, "r");
  const readable = {
    size: async () => BigInt(fs.fstatSync(fd).size),
    read: async (offset, length) => {
      const buf = Buffer.alloc(Number(length));
      fs.readSync(fd, buf, 0, Number(length), Number(offset));
      return new Uint8Array(buf.buffer, buf.byteOffset, buf.length);
    },
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
  const types = new Map();
  const out = { counts: {}, schemas: {}, compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))], last_body: null };
  for await (const m of reader.readMessages()) {
    const channel = reader.channelsById.get(m.channelId);
    const schema = reader.schemasById.get(channel.schemaId);
    if (!types.has(schema.id)) types.set(schema.id, protobufFromBinaryDescriptor(schema.data).lookupType(schema.name));
    const decoded = types.get(schema.id).decode(m.data);
    out.counts[channel.topic] = (out.counts[channel.topic] || 0) + 1;
    out.schemas[channel.topic] = [schema.name, schema.encoding, channel.messageEncoding];
    if (channel.topic === "/streamcap/body") {
      // types built from the descriptor set keep the .proto field names (snake_case)
      out.last_body = { track_id: decoded.track_id, frame_index: Number(decoded.frame_index), keypoints3d: Array.from(decoded.keypoints3d) };
    }
  }
  console.log(JSON.stringify(out));
}
main(process.argv[1]).catch((e) => { console.error(e); process.exit(1); });
"""


def _node_env() -> dict[str, str]:
    if shutil.which("node") is None:
        pytest.skip("node is not installed")
    env = dict(os.environ)
    extra = os.environ.get("STREAMCAP_NODE_MODULES")
    if extra:
        env["NODE_PATH"] = os.pathsep.join(p for p in (extra, env.get("NODE_PATH")) if p)
    probe = subprocess.run(["node", "-e", "require('@mcap/core'); require('@mcap/support')"], env=env, capture_output=True)
    if probe.returncode != 0:
        pytest.skip("@mcap/core / @mcap/support not installed for node (see this module's docstring)")
    return env


def test_typescript_mcap_reader_sees_our_schemas_topics_and_counts(tmp_path, rng):
    env = _node_env()
    path = tmp_path / "for-node.mcap"
    written, _ = _write_session(path, rng, frames=6)
    run = subprocess.run(["node", "-e", NODE_SCRIPT, str(path)], env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["counts"] == {t: len(v) for t, v in written.items()}
    assert out["schemas"] == {t: [rec.TOPIC_TYPES[t], "protobuf", "protobuf"] for t in written}
    assert out["compression"] == ["zstd"]
    last = written[rec.TOPIC_BODY][-1][1]
    assert (out["last_body"]["track_id"], out["last_body"]["frame_index"]) == (last.track_id, last.frame_index)
    np.testing.assert_array_equal(np.float32(out["last_body"]["keypoints3d"]), np.float32(last.keypoints3d))

