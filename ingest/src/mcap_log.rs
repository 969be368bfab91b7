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

fn map(path: &Path) -> Result<memmap2::Mmap> {
    let f = File::open(path).at(path)?;
    // Safety: lake files are immutable once committed; nothing truncates
    // them while they are mapped.
    unsafe { memmap2::Mmap::map(&f) }.at(path)
}

/// Every event of a finished file, in file order.
pub fn read_all(path: &Path) -> Result<Vec<(u64, Event)>> {
    let bytes = map(path)?;
    let stream =
        mcap::MessageStream::new(&bytes).map_err(|e| Error::corrupt(path, format!("not an MCAP file: {e}")))?;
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
    let opts = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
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
