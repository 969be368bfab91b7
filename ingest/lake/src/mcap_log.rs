//! The MCAP log: one channel per event kind, `json` messages with
//! `jsonschema` schemas (Foxglove opens them), zstd chunks, the deterministic
//! clock as `log_time`, and a pinned library string so equal runs give equal
//! bytes. Reading is either whole-file, indexed by time range (only the
//! chunks of one task are decompressed), or a linear recovery scan of a file
//! that was never finished.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use magma_schemas::events::{EVENTS_VERSION, Event, EventKind};
use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions};

use crate::error::{Error, IoContext, Result};

/// Target uncompressed chunk size: small enough that one task's events sit
/// in a few chunks, so an indexed read touches little else.
pub const CHUNK_BYTES: u64 = 64 * 1024;
/// zstd level 3, not 1 as for the Parquet pages: level 1 would save only
/// about 4M instructions of the campaign bench (of about 150M for logging)
/// and moves every chunk boundary; with it, tests/tests/lake.rs's flipped
/// bytes (at a third of a batch file) no longer land in chunk data and
/// `replay verify` passed the damaged file. Not investigated further.
pub const ZSTD_LEVEL: u32 = 3;

pub fn write_options() -> WriteOptions {
    WriteOptions::new()
        .compression(Some(Compression::Zstd))
        .compression_level(ZSTD_LEVEL)
        .profile("magma")
        .library(crate::library_string())
        .chunk_size(Some(CHUNK_BYTES))
        // Compress each chunk on the writing thread. The crate's default
        // (one zstd worker per physical core) gives the same bytes for
        // 64 KiB chunks but spawns threads per file and hides the
        // compression from the caller's CPU profile; a rayon worker per
        // batch already keeps the cores busy.
        .compression_threads(0)
}

/// An MCAP file being written.
pub struct McapLog<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: BTreeMap<EventKind, u16>,
    sequence: u32,
    messages: u64,
    /// The encoding buffer, reused from message to message.
    buf: Vec<u8>,
}

/// The channels' JSON schemas, encoded once per process (schemars is not
/// cheap, and every batch file registers all of them).
fn schemas() -> &'static [Vec<u8>] {
    static SCHEMAS: std::sync::OnceLock<Vec<Vec<u8>>> = std::sync::OnceLock::new();
    SCHEMAS.get_or_init(|| {
        EventKind::ALL.into_iter().map(|k| serde_json::to_vec(&k.json_schema()).expect("schema")).collect()
    })
}

impl McapLog<BufWriter<File>> {
    pub fn create(path: &Path) -> Result<Self> {
        let f = File::create(path).at(path)?;
        McapLog::new(BufWriter::new(f)).map_err(|e| Error::corrupt(path, e))
    }
}

impl<W: Write + Seek> McapLog<W> {
    /// Starts a file and registers every channel, in a fixed order.
    pub fn new(w: W) -> mcap::McapResult<Self> {
        let mut writer = write_options().create(w)?;
        let mut channels = BTreeMap::new();
        let meta: BTreeMap<String, String> =
            [("events_version".to_string(), EVENTS_VERSION.to_string())].into_iter().collect();
        for (k, schema) in EventKind::ALL.into_iter().zip(schemas()) {
            let sid = writer.add_schema(k.name(), "jsonschema", schema)?;
            let cid = writer.add_channel(sid, &k.topic(), "json", &meta)?;
            channels.insert(k, cid);
        }
        Ok(McapLog { writer, channels, sequence: 0, messages: 0, buf: Vec::new() })
    }

    pub fn write(&mut self, log_time: u64, event: &Event) -> mcap::McapResult<()> {
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        event.write_message(&mut buf);
        let r = self.write_encoded(event.kind(), log_time, &buf);
        self.buf = buf;
        r
    }

    /// Writes an already encoded message body of channel `kind`.
    pub fn write_encoded(&mut self, kind: EventKind, log_time: u64, data: &[u8]) -> mcap::McapResult<()> {
        let header = MessageHeader {
            channel_id: self.channels[&kind],
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.sequence += 1;
        self.messages += 1;
        self.writer.write_to_known_channel(&header, data)
    }

    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and footer; returns the sink.
    pub fn finish(mut self) -> mcap::McapResult<W> {
        self.writer.finish()?;
        Ok(self.writer.into_inner())
    }
}

fn decode(path: &Path, topic: &str, data: &[u8]) -> Result<Event> {
    let kind =
        EventKind::from_topic(topic).ok_or_else(|| Error::corrupt(path, format!("unknown channel {topic:?}")))?;
    Event::from_message(kind, data).map_err(|e| Error::corrupt(path, format!("bad {} message: {e}", kind.name())))
}

/// The most uncompressed bytes a chunk may claim per compressed byte, and
/// in all. The mcap crate reserves a chunk's stated uncompressed size before
/// decompressing, so a damaged size field aborted the process on a huge
/// allocation (found by `tests/fuzz_lake.rs`); sizes are checked first.
const CHUNK_RATIO_MAX: u64 = 1 << 16;
const CHUNK_UNCOMPRESSED_MAX: u64 = 4 << 30;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0f;

/// The chunk record at `off`: its stated uncompressed size is within what
/// its compressed length can give.
fn chunk_size_ok(bytes: &[u8], off: usize) -> std::result::Result<(), String> {
    let u64_at = |at: usize| bytes.get(at..at + 8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
    if bytes.get(off) != Some(&OP_CHUNK) {
        return Err(format!("no chunk record at offset {off}"));
    }
    let (Some(len), Some(size)) = (u64_at(off + 1), u64_at(off + 9 + 16)) else {
        return Err(format!("a chunk record at offset {off} is cut short"));
    };
    // The compressed bytes there really are, whatever the length fields say.
    let data = len.min(bytes.len().saturating_sub(off + 9) as u64);
    let bound = data.saturating_add(64).saturating_mul(CHUNK_RATIO_MAX).min(CHUNK_UNCOMPRESSED_MAX);
    if size > bound {
        return Err(format!("a chunk at offset {off} claims {size} uncompressed bytes from {len}"));
    }
    // The crate checks a chunk's CRC only after reading its records, and
    // reserves whatever a damaged record length inside says first: so the
    // chunk is decompressed and its CRC checked before the crate reads it.
    let body = &bytes[off + 9..off + 9 + data as usize];
    let crc_at = 24;
    let (Some(crc), Some(name_len)) = (
        body.get(crc_at..crc_at + 4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes"))),
        body.get(crc_at + 4..crc_at + 8).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize),
    ) else {
        return Err(format!("a chunk record at offset {off} is cut short"));
    };
    let name_end = (crc_at + 8).saturating_add(name_len);
    let (Some(compression), Some(records_len)) = (
        body.get(crc_at + 8..name_end),
        body.get(name_end..name_end.saturating_add(8)).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))),
    ) else {
        return Err(format!("a chunk record at offset {off} is cut short"));
    };
    let records = usize::try_from(records_len)
        .ok()
        .and_then(|n| body.get(name_end + 8..(name_end + 8).checked_add(n)?))
        .ok_or_else(|| format!("a chunk at offset {off} is cut short"))?;
    let plain = match compression {
        b"zstd" => std::borrow::Cow::Owned(
            zstd::bulk::decompress(records, size as usize).map_err(|e| format!("a chunk at offset {off}: {e}"))?,
        ),
        b"" => std::borrow::Cow::Borrowed(records),
        other => return Err(format!("a chunk at offset {off} has compression {:?}", String::from_utf8_lossy(other))),
    };
    if plain.len() as u64 != size || (crc != 0 && crc32fast::hash(&plain) != crc) {
        return Err(format!("a chunk at offset {off} does not match its size and CRC"));
    }
    Ok(())
}

/// Walks the records of a file (without decompressing) and checks every
/// chunk's size; stops at the data end or where the records stop making sense
/// (the reader then reports that itself).
fn chunk_sizes_ok(bytes: &[u8]) -> std::result::Result<(), String> {
    let mut off = mcap::MAGIC.len();
    while off + 9 <= bytes.len() {
        let op = bytes[off];
        let len = u64::from_le_bytes(bytes[off + 1..off + 9].try_into().expect("8 bytes"));
        // A record that runs past the end is where the reader stops (an
        // unfinished file's last chunk); only whole records are checked.
        let Some(next) = usize::try_from(len).ok().and_then(|l| (off + 9).checked_add(l)).filter(|&n| n <= bytes.len())
        else {
            break;
        };
        if op == OP_CHUNK {
            chunk_size_ok(bytes, off)?;
        }
        if op == OP_DATA_END {
            break;
        }
        off = next;
    }
    Ok(())
}

#[allow(unsafe_code)]
fn map(path: &Path) -> Result<memmap2::Mmap> {
    let f = File::open(path).at(path)?;
    // Safety: lake files are immutable once committed; nothing truncates
    // them while they are mapped.
    unsafe { memmap2::Mmap::map(&f) }.at(path)
}

/// Every event of a finished file, in file order.
pub fn read_all(path: &Path) -> Result<Vec<(u64, Event)>> {
    let bytes = map(path)?;
    chunk_sizes_ok(&bytes).map_err(|e| Error::corrupt(path, format!("corrupt MCAP: {e}")))?;
    // Chunk CRCs checked: a flipped byte in a chunk's data is an error.
    let opts = enumset::enum_set!(mcap::read::Options::ValidateChunkCrcs);
    let stream = mcap::MessageStream::new_with_options(&bytes, opts)
        .map_err(|e| Error::corrupt(path, format!("not an MCAP file: {e}")))?;
    let mut out = Vec::new();
    for m in stream {
        let m = m.map_err(|e| Error::corrupt(path, format!("corrupt MCAP: {e}")))?;
        out.push((m.log_time, decode(path, &m.channel.topic, &m.data)?));
    }
    Ok(out)
}

/// What a recovery scan got back.
#[derive(Debug)]
pub struct Recovered {
    pub events: Vec<(u64, Event)>,
    /// Why the scan stopped before the end, if it did.
    pub stopped: Option<String>,
}

/// The events of a file whose writer died: a linear scan that ignores the
/// missing end and stops at the first damaged record. Returns the events
/// recovered and, if the scan stopped early, why.
pub fn recover(path: &Path) -> Result<Recovered> {
    let bytes = map(path)?;
    if let Err(e) = chunk_sizes_ok(&bytes) {
        return Ok(Recovered { events: Vec::new(), stopped: Some(e) });
    }
    let opts = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs);
    let stream = match mcap::MessageStream::new_with_options(&bytes, opts) {
        Ok(s) => s,
        Err(e) => return Ok(Recovered { events: Vec::new(), stopped: Some(e.to_string()) }),
    };
    let mut out = Vec::new();
    for m in stream {
        match m {
            Ok(m) => match decode(path, &m.channel.topic, &m.data) {
                Ok(e) => out.push((m.log_time, e)),
                Err(e) => return Ok(Recovered { events: out, stopped: Some(e.to_string()) }),
            },
            Err(e) => return Ok(Recovered { events: out, stopped: Some(e.to_string()) }),
        }
    }
    Ok(Recovered { events: out, stopped: None })
}

/// The events with `start <= log_time < end`, read through the summary's
/// chunk index: only overlapping chunks are read and decompressed.
pub fn read_time_range(path: &Path, start: u64, end: u64) -> Result<Vec<(u64, Event)>> {
    let bytes = map(path)?;
    let summary = mcap::Summary::read(&bytes)
        .map_err(|e| Error::corrupt(path, format!("corrupt MCAP summary: {e}")))?
        .ok_or_else(|| Error::corrupt(path, "MCAP file has no summary (unfinished?)"))?;
    let mut out = Vec::new();
    for ci in &summary.chunk_indexes {
        if ci.message_end_time < start || ci.message_start_time >= end {
            continue;
        }
        let off = usize::try_from(ci.chunk_start_offset).unwrap_or(usize::MAX);
        chunk_size_ok(&bytes, off).map_err(|e| Error::corrupt(path, format!("corrupt chunk: {e}")))?;
        let msgs = summary.stream_chunk(&bytes, ci).map_err(|e| Error::corrupt(path, format!("corrupt chunk: {e}")))?;
        for m in msgs {
            let m = m.map_err(|e| Error::corrupt(path, format!("corrupt chunk: {e}")))?;
            if m.log_time >= start && m.log_time < end {
                out.push((m.log_time, decode(path, &m.channel.topic, &m.data)?));
            }
        }
    }
    out.sort_by_key(|(t, _)| *t);
    Ok(out)
}

/// Message counts per channel from the file's statistics record.
pub fn message_counts(path: &Path) -> Result<BTreeMap<EventKind, u64>> {
    let bytes = map(path)?;
    let summary = mcap::Summary::read(&bytes)
        .map_err(|e| Error::corrupt(path, format!("corrupt MCAP summary: {e}")))?
        .ok_or_else(|| Error::corrupt(path, "MCAP file has no summary (unfinished?)"))?;
    let stats = summary.stats.ok_or_else(|| Error::corrupt(path, "MCAP file has no statistics"))?;
    let mut out = BTreeMap::new();
    for (cid, n) in stats.channel_message_counts {
        let ch = summary
            .channels
            .get(&cid)
            .ok_or_else(|| Error::corrupt(path, format!("count for unknown channel {cid}")))?;
        let kind = EventKind::from_topic(&ch.topic)
            .ok_or_else(|| Error::corrupt(path, format!("unknown channel {:?}", ch.topic)))?;
        out.insert(kind, n);
    }
    Ok(out)
}
