//! MCAP recordings: round trip, and a file cut at every byte yields exactly the complete chunks.

mod common;

use common::{reals, sample_header, Rng};
use rsdfm_codec::recording::{
    collab_topic, sender_of_collab_topic, Recorder, RecorderOptions, Recording, COLLAB_SCHEMA_ENCODING,
    COLLAB_SCHEMA_NAME,
};
use rsdfm_codec::{encode, CodecError, Dtype, FORMAT_VERSION, MESSAGE_ENCODING};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("rsdfm-codec-{}-{name}.mcap", std::process::id()))
}

/// What a recording holds, in log-time order: (topic, log time ns, message bytes).
type Logged = Vec<(String, u64, Vec<u8>)>;

/// A small wire message from `sender` with random values (incompressible enough to fill chunks).
fn message(sender: u32, seq: u64, rng: &mut Rng) -> Vec<u8> {
    let values: Vec<f32> = (0..2 * 6 * 6).map(|_| rng.range(-1.0, 1.0) as f32).collect();
    let tensors = vec![("high".to_string(), vec![2, 6, 6], values)];
    let header = rsdfm_codec::Header { sender, seq, ..sample_header() };
    encode(&header, &reals(&tensors, Dtype::Int8), 0).unwrap()
}

/// Writes a session of two senders plus a JSON channel with ~300-byte chunks; returns the expected
/// `(topic, log_time_ns, data)` in log-time order.
fn write_session(path: &Path) -> Logged {
    let metadata = BTreeMap::from([("config".to_string(), "{\"uavs\": 2}".to_string())]);
    let options = RecorderOptions { chunk_size: 300, zstd_level: 3 };
    let mut recorder = Recorder::create(path, &metadata, "session", options).unwrap();
    let mut rng = Rng::new(1);
    let mut expected = Vec::new();
    for frame in 0..6u64 {
        for sender in [0u32, 7] {
            let data = message(sender, frame, &mut rng);
            let t = 1_000 + frame * 100 + u64::from(sender);
            recorder.write_message(&data, t).unwrap();
            expected.push((collab_topic(sender), t, data));
        }
        let json = format!("{{\"frame\": {frame}}}").into_bytes();
        let t = 1_000 + frame * 100 + 50;
        recorder.write_json("/poses", "foxglove.FrameTransform", "{\"type\": \"object\"}", &json, t).unwrap();
        expected.push(("/poses".to_string(), t, json));
    }
    recorder.add_metadata("result", &BTreeMap::from([("frames".to_string(), "6".to_string())])).unwrap();
    recorder.close().unwrap();
    recorder.close().unwrap();
    expected.sort_by_key(|(_, t, _)| *t);
    expected
}

fn messages(recording: &Recording) -> Vec<(String, u64, Vec<u8>)> {
    recording
        .messages
        .iter()
        .map(|m| (recording.channels[m.channel].topic.clone(), m.log_time_ns, m.data.clone()))
        .collect()
}

/// The bytes of a [`write_session`] file (written under `name`, then removed) and what it holds.
fn session_bytes(name: &str) -> (Vec<u8>, Logged) {
    let path = temp_path(name);
    let expected = write_session(&path);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::remove_file(&path).unwrap();
    (bytes, expected)
}

#[test]
fn round_trip_channels_metadata_and_messages() {
    let path = temp_path("round-trip");
    let expected = write_session(&path);
    let recording = Recording::read(&path).unwrap();
    std::fs::remove_file(&path).unwrap();
    assert!(!recording.truncated, "{:?}", recording.warnings);
    assert!(recording.warnings.is_empty());
    assert_eq!(messages(&recording), expected);
    let topics: Vec<_> =
        recording.channels.iter().map(|c| (c.topic.as_str(), c.message_encoding.as_str(), c.count)).collect();
    assert_eq!(
        topics,
        [
            ("/uav/0/collab", MESSAGE_ENCODING, 6),
            ("/uav/7/collab", MESSAGE_ENCODING, 6),
            ("/poses", "json", 6)
        ]
    );
    assert_eq!(recording.channels[0].schema_name, "rsdfm.CollabMessage");
    assert_eq!(recording.channels[2].schema_name, "foxglove.FrameTransform");
    assert_eq!(recording.metadata["session"]["config"], "{\"uavs\": 2}");
    assert_eq!(recording.metadata["result"]["frames"], "6");
}

#[test]
fn the_collab_schema_is_the_wire_format_spec() {
    let (bytes, _) = session_bytes("schema");
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let spec = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/wire-format.md")).unwrap();
    assert!(spec.lines().next().unwrap().ends_with(&format!("wire format version {FORMAT_VERSION}")));
    let collab: Vec<_> = summary.channels.values().filter(|c| c.topic.ends_with("/collab")).collect();
    assert_eq!(collab.len(), 2);
    for channel in collab {
        let schema = channel.schema.as_ref().unwrap();
        assert_eq!(
            (schema.name.as_str(), schema.encoding.as_str()),
            (COLLAB_SCHEMA_NAME, COLLAB_SCHEMA_ENCODING)
        );
        assert_eq!(std::str::from_utf8(&schema.data).unwrap(), spec);
    }
}

#[test]
fn a_file_cut_at_any_byte_yields_the_complete_chunks() {
    let (bytes, _) = session_bytes("cut");
    let full = Recording::from_bytes(&bytes).unwrap();
    // Chunk boundaries and message counts from the summary section of the complete file.
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert!(summary.chunk_indexes.len() >= 5, "{} chunks", summary.chunk_indexes.len());
    let chunk_ends: Vec<(u64, usize)> = summary
        .chunk_indexes
        .iter()
        .map(|index| {
            let count = summary.stream_chunk(&bytes, index).unwrap().count();
            (index.chunk_start_offset + index.chunk_length, count)
        })
        .collect();
    let all = messages(&full);
    for cut in 0..bytes.len() {
        let recording = Recording::from_bytes(&bytes[..cut]).unwrap();
        assert!(recording.truncated, "cut at {cut}");
        assert_eq!(recording.warnings.len(), 1, "cut at {cut}");
        let complete: usize = chunk_ends.iter().filter(|(end, _)| *end <= cut as u64).map(|(_, n)| n).sum();
        let got = messages(&recording);
        assert_eq!(got.len(), complete, "cut at {cut}");
        // The messages read are exactly those of the first complete chunks (file order = log-time order here).
        assert_eq!(got, all[..complete], "cut at {cut}");
    }
}

#[test]
fn misuse_is_a_recording_error() {
    let path = temp_path("misuse");
    let mut recorder =
        Recorder::create(&path, &BTreeMap::new(), "session", RecorderOptions::default()).unwrap();
    recorder.write_json("/t", "a", "{}", b"{}", 1).unwrap();
    assert!(matches!(recorder.write_json("/t", "b", "{}", b"{}", 2), Err(CodecError::Recording { .. })));
    assert!(matches!(recorder.write_message(b"RSDF", 3), Err(CodecError::Truncated { .. })));
    recorder.close().unwrap();
    assert!(matches!(recorder.write_json("/t", "a", "{}", b"{}", 4), Err(CodecError::Recording { .. })));
    std::fs::remove_file(&path).unwrap();
    let zip = Recording::from_bytes(b"PK\x03\x04 not mcap").unwrap_err();
    assert_eq!(
        zip.to_string(),
        r#"recording: not an MCAP file: it starts with "PK\x03\x04 not", not "\x89MCAP0\r\n""#
    );
    // The file system's error is kept beneath, as the source.
    let missing = Recording::read(&temp_path("missing")).unwrap_err();
    assert!(matches!(missing, CodecError::Recording { .. }), "{missing:?}");
    let io = std::error::Error::source(&missing).and_then(|e| e.downcast_ref::<std::io::Error>());
    assert_eq!(io.map(std::io::Error::kind), Some(std::io::ErrorKind::NotFound), "{missing:?}");
}

#[test]
fn a_damaged_chunk_is_skipped_with_a_warning() {
    let (mut bytes, expected) = session_bytes("damaged");
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let second = &summary.chunk_indexes[1];
    let lost = summary.stream_chunk(&bytes, second).unwrap().count();
    // A byte in the middle of the second chunk's compressed records.
    let at = (second.chunk_start_offset + second.chunk_length - 8) as usize;
    bytes[at] ^= 0xFF;
    let recording = Recording::from_bytes(&bytes).unwrap();
    assert!(!recording.truncated);
    assert_eq!(recording.warnings.len(), 1, "{:?}", recording.warnings);
    assert!(recording.warnings[0].contains("damaged chunk"));
    // Later messages on a channel whose record was in the damaged chunk are kept via the summary's copy.
    assert_eq!(recording.messages.len(), expected.len() - lost);
    assert!(lost > 0 && recording.channels.len() == 3);
}

#[test]
fn the_sender_of_a_collab_topic_is_the_inverse_of_collab_topic() {
    for sender in [0, 7, 42, u32::MAX] {
        assert_eq!(sender_of_collab_topic(&collab_topic(sender)), Some(sender));
    }
    assert_eq!(collab_topic(7), "/uav/7/collab");
    for other in [
        "/uav/7/local",
        "/uav//collab",
        "/uav/007/collab",
        "/uav/+7/collab",
        "/uav/-7/collab",
        "/uav/4294967296/collab",
        "/uav/7/collab/",
        "uav/7/collab",
        "/tf",
    ] {
        assert_eq!(sender_of_collab_topic(other), None, "{other}");
    }
}
