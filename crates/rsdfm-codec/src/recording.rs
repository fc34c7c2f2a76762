//! MCAP session recordings (docs/design.md §7).
//!
//! [`Recorder`] writes a chunked, zstd-compressed MCAP file: one channel per sender
//! (`/uav/<id>/collab`, message encoding [`MESSAGE_ENCODING`], whose schema is the wire format's spec), JSON
//! channels (`jsonschema` schemas, e.g. Foxglove's `foxglove.Grid`), and metadata records.
//!
//! [`Recording::read`] scans a file linearly from the start and never relies on the summary section:
//! a chunk's messages are kept only once the whole chunk has been read and its CRC verified, so a file
//! cut at any byte yields every message of every complete chunk, then reports `truncated`.

use crate::error::{CodecError, Result};
use crate::wire::{self, MESSAGE_ENCODING};
use mcap::records::{MessageHeader, Metadata, Record};
use mcap::{McapError, WriteOptions, Writer};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

/// Schema name of the collaboration channels.
pub const COLLAB_SCHEMA_NAME: &str = "rsdfm.CollabMessage";
/// Schema encoding of the collaboration channels: the schema data is the spec, as Markdown.
pub const COLLAB_SCHEMA_ENCODING: &str = "rsdfm-wire-spec";
/// Schema data of the collaboration channels: the crate's `wire-format.md`, the normative spec of the
/// messages (docs/design.md §7: schema = the spec), so a recording carries the description of its own bytes.
pub const COLLAB_SCHEMA_DATA: &str = include_str!("../wire-format.md");
/// The first bytes of every MCAP file (MCAP spec, "Magic").
pub const MCAP_MAGIC: &[u8] = mcap::MAGIC;
/// Message encoding of JSON channels.
pub const JSON_ENCODING: &str = "json";
/// Schema encoding of JSON channels.
pub const JSONSCHEMA_ENCODING: &str = "jsonschema";

/// The topic of sender `sender`'s collaboration messages: `/uav/<sender>/collab`.
pub fn collab_topic(sender: u32) -> String {
    format!("/uav/{sender}/collab")
}

/// The sender whose collaboration topic `topic` is (the inverse of [`collab_topic`]); `None` for every
/// other topic, including spellings `collab_topic` never writes (`/uav/007/collab`, `/uav/+7/collab`).
pub fn sender_of_collab_topic(topic: &str) -> Option<u32> {
    let id = topic.strip_prefix("/uav/")?.strip_suffix("/collab")?;
    id.parse().ok().filter(|&sender| collab_topic(sender) == topic)
}

/// A [`CodecError::Recording`] of `context`, with the I/O or MCAP error `source` beneath it.
fn recording_error(context: &str, source: impl std::error::Error + Send + Sync + 'static) -> CodecError {
    CodecError::Recording { context: context.to_string(), source: Some(Box::new(source)) }
}

/// Writer settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderOptions {
    /// Uncompressed bytes after which a chunk is closed (smaller chunks lose less when a process dies).
    pub chunk_size: u64,
    /// zstd level of the chunks.
    pub zstd_level: u32,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        RecorderOptions { chunk_size: 1 << 20, zstd_level: 3 }
    }
}

/// Writes one session's MCAP file.
pub struct Recorder {
    /// `None` once closed.
    writer: Option<Writer<BufWriter<File>>>,
    /// Channel id and schema (name, data) of each topic written so far.
    channels: HashMap<String, (u16, String, String)>,
    /// MCAP sequence number of the next message of each channel.
    sequences: HashMap<u16, u32>,
}

impl Recorder {
    /// Creates `path` and writes a metadata record `name` holding `metadata` (the session's config).
    pub fn create(
        path: &Path,
        metadata: &BTreeMap<String, String>,
        name: &str,
        options: RecorderOptions,
    ) -> Result<Self> {
        let file = File::create(path)
            .map_err(|e| recording_error(&format!("cannot create {}", path.display()), e))?;
        let writer = WriteOptions::new()
            .profile("")
            .library(format!("rsdfm-codec {}", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.zstd_level)
            .chunk_size(Some(options.chunk_size))
            .create(BufWriter::new(file))
            .map_err(|e| recording_error("cannot start the MCAP file", e))?;
        let mut recorder =
            Recorder { writer: Some(writer), channels: HashMap::new(), sequences: HashMap::new() };
        recorder.add_metadata(name, metadata)?;
        Ok(recorder)
    }

    fn writer(&mut self) -> Result<&mut Writer<BufWriter<File>>> {
        self.writer.as_mut().ok_or_else(|| CodecError::recording("the recorder is closed"))
    }

    /// The channel of `topic`, created on first use; a topic keeps the schema it was created with.
    fn channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_encoding: &str,
        schema_data: &str,
        message_encoding: &str,
        channel_metadata: BTreeMap<String, String>,
    ) -> Result<u16> {
        if let Some((id, name, data)) = self.channels.get(topic) {
            if name != schema_name || data != schema_data {
                return Err(CodecError::recording(format!(
                    "topic {topic} was created with schema '{name}', cannot write schema '{schema_name}' to it"
                )));
            }
            return Ok(*id);
        }
        let writer = self.writer()?;
        let schema_id = writer
            .add_schema(schema_name, schema_encoding, schema_data.as_bytes())
            .map_err(|e| recording_error("cannot add a schema", e))?;
        let id = writer
            .add_channel(schema_id, topic, message_encoding, &channel_metadata)
            .map_err(|e| recording_error("cannot add a channel", e))?;
        self.channels.insert(topic.to_string(), (id, schema_name.to_string(), schema_data.to_string()));
        Ok(id)
    }

    fn write_to(&mut self, channel_id: u16, data: &[u8], log_time_ns: u64) -> Result<()> {
        let sequence = self.sequences.entry(channel_id).or_insert(0);
        let header = MessageHeader {
            channel_id,
            sequence: *sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        *sequence = sequence.wrapping_add(1);
        self.writer()?
            .write_to_known_channel(&header, data)
            .map_err(|e| recording_error("cannot write a message", e))
    }

    /// Records a wire message (verified first) on its sender's `/uav/<id>/collab` channel.
    pub fn write_message(&mut self, data: &[u8], log_time_ns: u64) -> Result<()> {
        self.write_message_on(None, data, log_time_ns)
    }

    /// Records a wire message (verified first) on `topic`, or on its sender's `/uav/<id>/collab` channel
    /// when `topic` is `None`. Other topics carry wire messages that are recorded but never sent, such as
    /// a UAV's own BEV kept so that a replay can rebuild its fusion.
    pub fn write_message_on(&mut self, topic: Option<&str>, data: &[u8], log_time_ns: u64) -> Result<()> {
        let info = wire::decode_header(data, &wire::DecodeLimits::DEFAULT)?;
        let sender = info.header.sender;
        let channel_metadata = BTreeMap::from([("sender".to_string(), sender.to_string())]);
        let topic = topic.map_or_else(|| collab_topic(sender), str::to_string);
        let id = self.channel(
            &topic,
            COLLAB_SCHEMA_NAME,
            COLLAB_SCHEMA_ENCODING,
            COLLAB_SCHEMA_DATA,
            MESSAGE_ENCODING,
            channel_metadata,
        )?;
        self.write_to(id, data, log_time_ns)
    }

    /// Records a JSON message on `topic`, whose schema is the JSON Schema `schema_json` named `schema_name`.
    pub fn write_json(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_json: &str,
        message_json: &[u8],
        log_time_ns: u64,
    ) -> Result<()> {
        if topic.is_empty() || schema_name.is_empty() {
            return Err(CodecError::recording("a JSON channel needs a topic and a schema name"));
        }
        if std::str::from_utf8(message_json).is_err() {
            return Err(CodecError::recording(format!("message on {topic} is not UTF-8 JSON")));
        }
        let id = self.channel(
            topic,
            schema_name,
            JSONSCHEMA_ENCODING,
            schema_json,
            JSON_ENCODING,
            BTreeMap::new(),
        )?;
        self.write_to(id, message_json, log_time_ns)
    }

    /// Writes a metadata record.
    pub fn add_metadata(&mut self, name: &str, values: &BTreeMap<String, String>) -> Result<()> {
        let record = Metadata { name: name.to_string(), metadata: values.clone() };
        self.writer()?.write_metadata(&record).map_err(|e| recording_error("cannot write metadata", e))
    }

    /// Finishes the file (last chunk, summary, footer) and closes it; later calls do nothing.
    pub fn close(&mut self) -> Result<()> {
        if let Some(mut writer) = self.writer.take() {
            writer.finish().map_err(|e| recording_error("cannot finish the MCAP file", e))?;
            let buffered = writer.into_inner();
            buffered
                .into_inner()
                .map_err(|e| recording_error("cannot flush the MCAP file", e.into_error()))?;
        }
        Ok(())
    }

    /// Whether [`Self::close`] has been called.
    pub fn is_closed(&self) -> bool {
        self.writer.is_none()
    }
}

/// One channel of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    pub topic: String,
    pub schema_name: String,
    pub message_encoding: String,
    /// Messages read on this channel.
    pub count: usize,
}

/// One message of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedMessage {
    /// Index into [`Recording::channels`].
    pub channel: usize,
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

/// Everything readable from a recording.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Recording {
    pub channels: Vec<ChannelInfo>,
    /// Metadata records by name (records sharing a name are merged, later keys winning).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Messages in log-time order (ties in file order).
    pub messages: Vec<RecordedMessage>,
    /// Whether the file ended (or broke) before its end magic.
    pub truncated: bool,
    /// What was skipped or where reading stopped, human-readable.
    pub warnings: Vec<String>,
}

/// Schemas and channels seen so far, and the messages read, keyed by MCAP ids.
#[derive(Default)]
struct ScanState {
    schemas: HashMap<u16, String>,
    channel_index: HashMap<u16, usize>,
    /// Messages whose channel record has not been seen (it may sit in a damaged chunk and be repeated
    /// in the summary section): `(channel id, log time, data)`.
    orphans: Vec<(u16, u64, Vec<u8>)>,
    recording: Recording,
}

impl ScanState {
    /// Applies one record; chunks are handled by the caller.
    fn apply(&mut self, record: Record<'_>) {
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(channel) => {
                if self.channel_index.contains_key(&channel.id) {
                    return;
                }
                let schema_name = self.schemas.get(&channel.schema_id).cloned().unwrap_or_default();
                self.channel_index.insert(channel.id, self.recording.channels.len());
                self.recording.channels.push(ChannelInfo {
                    topic: channel.topic,
                    schema_name,
                    message_encoding: channel.message_encoding,
                    count: 0,
                });
            }
            Record::Message { header, data } => match self.channel_index.get(&header.channel_id) {
                Some(&channel) => self.push(channel, header.log_time, data.into_owned()),
                None => self.orphans.push((header.channel_id, header.log_time, data.into_owned())),
            },
            Record::Metadata(metadata) => {
                self.recording.metadata.entry(metadata.name).or_default().extend(metadata.metadata);
            }
            _ => {}
        }
    }

    fn push(&mut self, channel: usize, log_time_ns: u64, data: Vec<u8>) {
        self.recording.channels[channel].count += 1;
        self.recording.messages.push(RecordedMessage { channel, log_time_ns, data });
    }

    /// Files the orphans whose channel turned up later; drops the rest with one warning; sorts.
    fn finish(mut self) -> Recording {
        let mut unknown = 0;
        for (id, log_time_ns, data) in std::mem::take(&mut self.orphans) {
            match self.channel_index.get(&id) {
                Some(&channel) => self.push(channel, log_time_ns, data),
                None => unknown += 1,
            }
        }
        if unknown > 0 {
            self.recording
                .warnings
                .push(format!("skipped {unknown} messages on channels with no channel record"));
        }
        self.recording.messages.sort_by_key(|m| m.log_time_ns);
        self.recording
    }
}

impl Recording {
    /// Reads the recording at `path` (see [`Self::from_bytes`]).
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path)
            .map_err(|e| recording_error(&format!("cannot read {}", path.display()), e))?;
        Self::from_bytes(&bytes)
    }

    /// Reads a recording from its bytes, tolerating a cut at any byte.
    ///
    /// Fails with [`CodecError::Recording`] only when the bytes are not an MCAP file at all; a file that
    /// stops early or is damaged part-way yields what came before and sets `truncated` with a warning.
    /// A damaged chunk inside an otherwise intact file is skipped with a warning.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let magic_len = mcap::MAGIC.len().min(bytes.len());
        if bytes[..magic_len] != mcap::MAGIC[..magic_len] {
            return Err(CodecError::recording(format!(
                "not an MCAP file: it starts with \"{}\", not \"{}\"",
                bytes[..magic_len].escape_ascii(),
                mcap::MAGIC.escape_ascii()
            )));
        }
        let mut state = ScanState::default();
        let reader = mcap::read::LinearReader::new(bytes).map_err(|e| recording_error("cannot read", e))?;
        let mut finished = false;
        for record in reader {
            match record {
                Ok(Record::Chunk { header, data }) => {
                    let start_time = header.message_start_time;
                    let inner: std::result::Result<Vec<Record<'_>>, McapError> =
                        match mcap::read::ChunkReader::new(header, &data) {
                            Ok(chunk) => chunk.collect(),
                            Err(e) => Err(e),
                        };
                    match inner {
                        Ok(records) => records.into_iter().for_each(|r| state.apply(r)),
                        Err(e) => state
                            .recording
                            .warnings
                            .push(format!("skipped a damaged chunk (first message at {start_time} ns): {e}")),
                    }
                }
                Ok(Record::Footer(_)) => finished = true,
                Ok(record) => state.apply(record),
                Err(e) => {
                    let n = state.recording.messages.len();
                    let why = match e {
                        McapError::UnexpectedEof => "the file ends early".to_string(),
                        other => format!("the file is damaged ({other})"),
                    };
                    state.recording.truncated = true;
                    state.recording.warnings.push(format!(
                        "recording is incomplete: {why}; read {n} messages from the complete chunks before it"
                    ));
                    break;
                }
            }
        }
        if !finished && !state.recording.truncated {
            state.recording.truncated = true;
            state.recording.warnings.push("recording has no footer".to_string());
        }
        Ok(state.finish())
    }
}
