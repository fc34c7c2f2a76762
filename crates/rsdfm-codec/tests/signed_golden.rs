//! Golden signed envelopes in `fixtures/wire/signed/` pin the envelope format: each committed envelope
//! must verify with the committed public key, carry what the manifest says, and be reproduced byte for
//! byte by signing its body again with the committed test key (Ed25519 signatures are deterministic).
//!
//! `RSDFM_REGEN_GOLDEN=1 cargo test -p rsdfm-codec --test signed_golden` rewrites them (only together
//! with an envelope version bump, or after the wire vectors they wrap were regenerated).

mod common;

use common::sample_message;
use rsdfm_codec::auth::{open, sign, Content, EnvelopeFields, EnvelopeLimits, Expect, Roster, SigningKey};
use rsdfm_codec::{decode, CodecError, DecodeLimits, Dtype};
use std::path::PathBuf;

/// The RFC 8032 §7.1 TEST 1 seed: a published test key, never a swarm's.
const SEED_HEX: &str = "9d61b19deffd5a60ba844af492ec2cc44449c5697b326919703bac031cae7f60";
const RECORD_BODY: &[u8] = b"{\"receiver\": 3, \"frame\": 42, \"deliveries\": []}";
/// The session (run id) both golden envelopes are signed for.
const SESSION: [u8; 16] = *b"rsdfm-golden-run";

/// `(file, content, channel)` of every golden envelope; both are signed by sender 3 at the sample
/// header's seq and stamp.
const CASES: [(&str, Content, &str); 2] = [
    ("message.signed.bin", Content::Message, "uav/3/collab"),
    ("record.signed.bin", Content::Record, "uav/3/link"),
];

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/wire/signed")
}

fn seed() -> [u8; 32] {
    let bytes: Vec<u8> =
        (0..64).step_by(2).map(|i| u8::from_str_radix(&SEED_HEX[i..i + 2], 16).unwrap()).collect();
    bytes.try_into().unwrap()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn body(content: Content) -> Vec<u8> {
    match content {
        Content::Message => sample_message(Dtype::Int8, 0),
        Content::Record => RECORD_BODY.to_vec(),
    }
}

fn fields(content: Content, channel: &str) -> EnvelopeFields<'_> {
    let header = common::sample_header();
    EnvelopeFields {
        content,
        channel,
        signer: header.sender,
        seq: header.seq,
        stamp_ns: header.stamp_ns,
        session: SESSION,
    }
}

/// The roster file (rsdfm-roster/1, as `rsdfm keygen` writes it) trusting the test key for sender 3.
fn roster_json() -> String {
    let public = hex(&SigningKey::from_seed(&seed()).public_key());
    format!("{{\n  \"format\": \"rsdfm-roster/1\",\n  \"algorithm\": \"ed25519\",\n  \"keys\": {{\"3\": \"{public}\"}}\n}}\n")
}

fn manifest() -> String {
    let header = common::sample_header();
    let cases: Vec<String> = CASES
        .iter()
        .map(|(file, content, channel)| {
            format!(
                "    {{\"file\": \"{file}\", \"content\": \"{}\", \"channel\": \"{channel}\"}}",
                content.name()
            )
        })
        .collect();
    format!(
        "{{\n  \"envelope_version\": {},\n  \"signer\": {},\n  \"seq\": {},\n  \"stamp_ns\": {},\n  \
         \"session\": \"{}\",\n  \
         \"key\": \"golden.key (RFC 8032 TEST 1 seed: a published test key)\",\n  \"roster\": \"roster.json\",\n  \
         \"message_body\": \"the wire message of fixtures/wire/int8.bin\",\n  \"record_body\": {:?},\n  \
         \"vectors\": [\n{}\n  ]\n}}\n",
        rsdfm_codec::auth::SIGNED_VERSION,
        header.sender,
        header.seq,
        header.stamp_ns,
        hex(&SESSION),
        String::from_utf8(RECORD_BODY.to_vec()).unwrap(),
        cases.join(",\n")
    )
}

fn regenerate() {
    let dir = fixtures();
    std::fs::create_dir_all(&dir).unwrap();
    let key = SigningKey::from_seed(&seed());
    for (file, content, channel) in CASES {
        std::fs::write(dir.join(file), sign(&fields(content, channel), &body(content), &key).unwrap())
            .unwrap();
    }
    std::fs::write(dir.join("golden.key"), key.to_pkcs8_pem().unwrap().as_bytes()).unwrap();
    std::fs::write(dir.join("roster.json"), roster_json()).unwrap();
    std::fs::write(dir.join("manifest.json"), manifest()).unwrap();
}

fn read(name: &str) -> Vec<u8> {
    let path = fixtures().join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn golden_envelopes_verify_and_re_sign_byte_for_byte() {
    if std::env::var_os("RSDFM_REGEN_GOLDEN").is_some() {
        regenerate();
    }
    assert_eq!(String::from_utf8(read("manifest.json")).unwrap(), manifest());
    assert_eq!(String::from_utf8(read("roster.json")).unwrap(), roster_json());
    let key = SigningKey::from_pkcs8_pem(std::str::from_utf8(&read("golden.key")).unwrap()).unwrap();
    assert_eq!(key.public_key(), SigningKey::from_seed(&seed()).public_key());
    let mut roster = Roster::new();
    roster.insert(3, &key.public_key()).unwrap();
    // The wrapped message is the committed wire vector of the same header and tensors.
    assert_eq!(body(Content::Message), std::fs::read(fixtures().join("../int8.bin")).unwrap());
    for (file, content, channel) in CASES {
        let golden = read(file);
        assert!(golden.len() < 4096, "{file}: keep golden vectors small");
        let expect = Expect {
            channel: Some(channel),
            sender: Some(3),
            session: Some(&SESSION),
            content: Some(content),
        };
        let signed = open(&golden, &roster, &expect, &EnvelopeLimits::default()).unwrap();
        assert_eq!((signed.content, signed.session), (content, SESSION), "{file}");
        assert_eq!(signed.body, &body(content)[..], "{file}");
        if content == Content::Message {
            decode(signed.body, &DecodeLimits::DEFAULT).unwrap();
        }
        for n in 1..golden.len() {
            let result = open(&golden[..n], &roster, &expect, &EnvelopeLimits::default());
            assert!(matches!(result, Err(CodecError::Truncated { .. })), "{file} cut at {n}: {result:?}");
        }
        let again = sign(&fields(content, channel), &body(content), &key).unwrap();
        assert!(again == golden, "{file}: signing the body again changed the bytes");
    }
}
