// Reads MCAP files with Foxglove's TypeScript MCAP reader (@mcap/core) and the
// chunk decompressors Foxglove's viewers load (@mcap/support's
// loadDecompressHandlers: @foxglove/wasm-lz4, -zstd, -bz2), and prints what
// each of its two paths saw, one JSON line per file:
//
//   {"path": ..., "indexed": VIEW, "stream": VIEW}
//
// "indexed" is McapIndexedReader (footer, summary, chunk and message indexes),
// "stream" is McapStreamReader fed the file front to back in small pieces
// (what a viewer does with a file it is still receiving). A VIEW holds the
// header, schemas, channels, per-channel message counts, first and last log
// times and a SHA-256 of their messages (times, sequence, payload), the
// statistics, metadata and attachment records, every record in the order
// the path gave it, and the JSON payloads of the topics named with --decode,
// decoded as Foxglove decodes them (TextDecoder, JSON.parse). 64-bit numbers
// are decimal strings, so nothing is rounded. A path that throws gives
// "ok": false, "error": its message, and what it had read before the error;
// "complete" is true once it has read the file to its closing magic.
// tests/ts_mcap.py builds the same VIEW with the Python mcap library, and the
// tests compare the two.
//
// usage: node read_mcap.mjs [--decode TOPIC]... FILE...

import { createHash } from "node:crypto";
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";
import { crc32 } from "node:zlib";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";

// The stream path's piece size: small against a run log's chunks (32 KiB by
// default), so chunks and records straddle the pieces as they do on a socket.
const STREAM_PIECE_BYTES = 4096;

const textDecoder = new TextDecoder();

function u64(value) {
  const b = Buffer.alloc(8);
  b.writeBigUInt64LE(BigInt(value));
  return b;
}

function u32(value) {
  const b = Buffer.alloc(4);
  b.writeUInt32LE(value);
  return b;
}

function sha256(bytes) {
  return createHash("sha256").update(bytes).digest("hex");
}

function mapObject(map) {
  return Object.fromEntries([...map.entries()].map(([k, v]) => [String(k), String(v)]));
}

// What a path saw; filled record by record, so an error leaves what came
// before it. `records` lists every record in the order the path gave it,
// each as a short array (a message by its channel, times, sequence and its
// payload's CRC-32), so two readers' answers can be
// compared record for record, up to where either stopped.
class View {
  constructor(decodeTopics) {
    this.decodeTopics = new Set(decodeTopics);
    this.ok = true;
    this.error = null;
    this.complete = false;
    this.header = null;
    this.schemas = new Map();
    this.channels = new Map();
    this.perChannel = new Map();
    this.messageCount = 0;
    this.statistics = null;
    this.metadata = [];
    this.attachments = [];
    this.compressions = new Set();
    this.chunkCount = 0;
    this.decoded = {};
    this.records = [];
  }

  onHeader(h) {
    this.header = { profile: h.profile, library: h.library };
    this.records.push(["header", h.profile, h.library]);
  }

  onSchema(s) {
    const schema = {
      id: s.id,
      name: s.name,
      encoding: s.encoding,
      data_size: s.data.byteLength,
      data_sha256: sha256(s.data),
    };
    this.schemas.set(s.id, schema);
    this.records.push(["schema", s.id, s.name, s.encoding, schema.data_sha256]);
  }

  onChannel(c) {
    const channel = {
      id: c.id,
      topic: c.topic,
      schema_id: c.schemaId,
      message_encoding: c.messageEncoding,
      metadata: mapObject(c.metadata),
    };
    this.channels.set(c.id, channel);
    this.records.push(["channel", c.id, c.topic, c.schemaId, c.messageEncoding, channel.metadata]);
  }

  onMessage(m) {
    const channel = this.channels.get(m.channelId);
    let per = this.perChannel.get(m.channelId);
    if (per === undefined) {
      per = {
        count: 0,
        first_log_time: m.logTime.toString(),
        last_log_time: null,
        first_sequence: m.sequence,
        last_sequence: null,
        json_errors: 0,
        hash: createHash("sha256"),
      };
      this.perChannel.set(m.channelId, per);
    }
    per.count += 1;
    per.last_log_time = m.logTime.toString();
    per.last_sequence = m.sequence;
    per.hash.update(u64(m.logTime));
    per.hash.update(u64(m.publishTime));
    per.hash.update(u32(m.sequence));
    per.hash.update(u32(m.data.byteLength));
    per.hash.update(m.data);
    this.messageCount += 1;
    this.records.push([
      "message",
      m.channelId,
      m.logTime.toString(),
      m.publishTime.toString(),
      m.sequence,
      crc32(m.data),
    ]);
    if (channel?.message_encoding === "json") {
      let value;
      try {
        value = JSON.parse(textDecoder.decode(m.data));
      } catch {
        per.json_errors += 1;
        return;
      }
      if (this.decodeTopics.has(channel.topic)) {
        (this.decoded[channel.topic] ??= []).push(value);
      }
    }
  }

  onStatistics(s) {
    this.statistics = {
      message_count: s.messageCount.toString(),
      schema_count: s.schemaCount,
      channel_count: s.channelCount,
      attachment_count: s.attachmentCount,
      metadata_count: s.metadataCount,
      chunk_count: s.chunkCount,
      message_start_time: s.messageStartTime.toString(),
      message_end_time: s.messageEndTime.toString(),
      channel_message_counts: mapObject(s.channelMessageCounts),
    };
    this.records.push(["statistics", this.statistics]);
  }

  onMetadata(m) {
    const metadata = { name: m.name, metadata: mapObject(m.metadata) };
    this.metadata.push(metadata);
    this.records.push(["metadata", metadata.name, metadata.metadata]);
  }

  onAttachment(a) {
    const attachment = {
      name: a.name,
      log_time: a.logTime.toString(),
      create_time: a.createTime.toString(),
      media_type: a.mediaType,
      data_size: a.data.byteLength,
      data_sha256: sha256(a.data),
    };
    this.attachments.push(attachment);
    this.records.push(["attachment", ...Object.values(attachment)]);
  }

  onChunk(compression, uncompressedSize) {
    this.chunkCount += 1;
    this.compressions.add(compression);
    this.records.push(["chunk", compression, uncompressedSize.toString()]);
  }

  fail(e) {
    this.ok = false;
    this.error = String(e?.message ?? e);
  }

  toJSON() {
    const byId = (m) => [...m.values()].sort((a, b) => a.id - b.id);
    const messages = {};
    for (const [id, per] of [...this.perChannel.entries()].sort((a, b) => a[0] - b[0])) {
      const { hash, ...rest } = per;
      messages[String(id)] = { ...rest, sha256: hash.digest("hex") };
    }
    return {
      ok: this.ok,
      error: this.error,
      complete: this.complete,
      header: this.header,
      schemas: byId(this.schemas),
      channels: byId(this.channels),
      message_count: this.messageCount,
      messages,
      statistics: this.statistics,
      metadata: this.metadata,
      attachments: this.attachments,
      chunk_count: this.chunkCount,
      compressions: [...this.compressions].sort(),
      decoded: this.decoded,
      records: this.records,
    };
  }
}

// Both paths read the file from memory, read once: a run log is a few MB at
// most, and a file read per piece costs a thread-pool round trip each.
async function readIndexed(bytes, decompressHandlers, decodeTopics) {
  const view = new View(decodeTopics);
  try {
    const readable = {
      size: async () => BigInt(bytes.byteLength),
      read: async (offset, size) => {
        if (offset + size > BigInt(bytes.byteLength)) {
          throw new Error(`read of ${size} bytes at ${offset}: the file ends first`);
        }
        // a copy, as a file read gives: the reader may keep what it was given
        return bytes.slice(Number(offset), Number(offset + size));
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    view.onHeader(reader.header);
    const byId = (map) => [...map.values()].sort((a, b) => a.id - b.id);
    for (const s of byId(reader.schemasById)) view.onSchema(s);
    for (const c of byId(reader.channelsById)) view.onChannel(c);
    if (reader.statistics) view.onStatistics(reader.statistics);
    for (const c of reader.chunkIndexes) view.onChunk(c.compression, c.uncompressedSize);
    for await (const m of reader.readMessages()) view.onMessage(m);
    for await (const m of reader.readMetadata()) view.onMetadata(m);
    for await (const a of reader.readAttachments()) view.onAttachment(a);
    view.complete = true;
  } catch (e) {
    view.fail(e);
  }
  return view;
}

function readStream(bytes, decompressHandlers, decodeTopics) {
  const view = new View(decodeTopics);
  const reader = new McapStreamReader({ decompressHandlers, includeChunks: true });
  try {
    for (let at = 0; at < bytes.byteLength; at += STREAM_PIECE_BYTES) {
      if (reader.done()) {
        throw new Error("bytes after the footer and closing magic");
      }
      reader.append(bytes.slice(at, at + STREAM_PIECE_BYTES));
      for (let r; (r = reader.nextRecord()); ) {
        switch (r.type) {
          case "Header":
            view.onHeader(r);
            break;
          case "Schema":
            view.onSchema(r);
            break;
          case "Channel":
            view.onChannel(r);
            break;
          case "Message":
            view.onMessage(r);
            break;
          case "Chunk":
            view.onChunk(r.compression, r.uncompressedSize);
            break;
          case "Statistics":
            view.onStatistics(r);
            break;
          case "Metadata":
            view.onMetadata(r);
            break;
          case "Attachment":
            view.onAttachment(r);
            break;
          default:
            break;
        }
      }
    }
    // Not done: the file ended before its footer and closing magic (a cut
    // log). The reader raises nothing for that; it only waits for more bytes.
    view.complete = reader.done();
  } catch (e) {
    view.fail(e);
  }
  return view;
}

// Each file and path gets decompressors of its own: @mcap/support's handlers
// (what Foxglove's viewers load), with the LZ4 one built on a fresh instance
// of @foxglove/wasm-lz4 (the same function and wrapper). That package keeps
// one LZ4 decompression context for its module's life and never resets it
// after a failed frame, so after one damaged chunk every later LZ4 chunk in
// the same instance fails too ("Error during decompression"), clean files
// included; reading a damaged copy would otherwise spoil every file after it.
const require = createRequire(import.meta.url);
const LZ4_MODULES = ["@foxglove/wasm-lz4", "@foxglove/wasm-lz4/dist/wasm-lz4.js"];

async function freshDecompressHandlers() {
  const shared = await loadDecompressHandlers();
  for (const name of LZ4_MODULES) delete require.cache[require.resolve(name)];
  const decompressLZ4 = require(LZ4_MODULES[0]);
  await decompressLZ4.isLoaded;
  return {
    ...shared,
    lz4: (buffer, decompressedSize) =>
      new Uint8Array(decompressLZ4(buffer, Number(decompressedSize))),
  };
}

async function main(argv) {
  const decodeTopics = [];
  const files = [];
  for (let i = 0; i < argv.length; i++) {
    if (argv[i] === "--decode") {
      if (i + 1 >= argv.length) {
        process.stderr.write("read_mcap: --decode needs a topic\n");
        return 2;
      }
      decodeTopics.push(argv[++i]);
    } else {
      files.push(argv[i]);
    }
  }
  if (files.length === 0) {
    process.stderr.write("usage: node read_mcap.mjs [--decode TOPIC]... FILE...\n");
    return 2;
  }
  for (const path of files) {
    let bytes;
    try {
      bytes = new Uint8Array(await readFile(path));
    } catch (e) {
      const unread = new View(decodeTopics);
      unread.fail(e);
      process.stdout.write(JSON.stringify({ path, indexed: unread, stream: unread }) + "\n");
      continue;
    }
    const indexed = await readIndexed(bytes, await freshDecompressHandlers(), decodeTopics);
    const stream = readStream(bytes, await freshDecompressHandlers(), decodeTopics);
    process.stdout.write(JSON.stringify({ path, indexed, stream }) + "\n");
  }
  return 0;
}

process.exitCode = await main(process.argv.slice(2));
