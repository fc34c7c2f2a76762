//! Signed envelopes: the layout as the spec writes it, every refusal with its reason, replay protection,
//! and corrupted or random input that must fail without a panic.

mod common;

use common::{sample_header, sample_message, Rng};
use ed25519_dalek::Signer;
use proptest::prelude::*;
use rsdfm_codec::auth::{
    self, open, sign, sign_message, Content, EnvelopeFields, EnvelopeLimits, Expect, Roster, SigningKey,
    Verifier, ENVELOPE_HEADER_LEN,
};
use rsdfm_codec::{AuthFailure, CodecError, Dtype};

const SEED: [u8; 32] = [7; 32];
const OTHER_SEED: [u8; 32] = [9; 32];
const CHANNEL: &str = "uav/3/collab";
/// The run the test envelopes belong to.
const SESSION: [u8; 16] = *b"rsdfm-test-run-1";

fn roster_of(entries: &[(u32, &SigningKey)]) -> Roster {
    let mut roster = Roster::new();
    for (sender, key) in entries {
        roster.insert(*sender, &key.public_key()).unwrap();
    }
    roster
}

/// The sample message (sender 3) signed by sender 3's key, and a roster that trusts that key.
fn signed_sample() -> (Vec<u8>, Vec<u8>, Roster) {
    let key = SigningKey::from_seed(&SEED);
    let message = sample_message(Dtype::Int8, 0);
    let envelope = sign_message(&message, CHANNEL, &SESSION, &key).unwrap();
    (message, envelope, roster_of(&[(3, &key)]))
}

fn reason(result: Result<impl std::fmt::Debug, CodecError>) -> AuthFailure {
    match result {
        Err(CodecError::Authentication { reason, .. }) => reason,
        other => panic!("expected an authentication failure, got {other:?}"),
    }
}

fn open_default<'a>(data: &'a [u8], roster: &Roster) -> rsdfm_codec::Result<auth::Signed<'a>> {
    open(data, roster, &Expect::default(), &EnvelopeLimits::default())
}

/// Signs arbitrary bytes with the seed's key, as a sender that follows the spec would.
fn raw_signature(seed: &[u8; 32], signed_bytes: &[u8]) -> [u8; 64] {
    ed25519_dalek::SigningKey::from_bytes(seed).sign(signed_bytes).to_bytes()
}

#[test]
fn rfc8032_test_vector_1_public_key() {
    // RFC 8032 §7.1, TEST 1: the secret key (seed) and the public key it derives.
    let seed: [u8; 32] =
        hex("9d61b19deffd5a60ba844af492ec2cc44449c5697b326919703bac031cae7f60").try_into().unwrap();
    let public = hex("d75a980182b10ab7d54bfed3c964073a0ee172f3daa62325af021a68f707511a");
    assert_eq!(SigningKey::from_seed(&seed).public_key().to_vec(), public);
}

fn hex(text: &str) -> Vec<u8> {
    (0..text.len()).step_by(2).map(|i| u8::from_str_radix(&text[i..i + 2], 16).unwrap()).collect()
}

#[test]
fn envelope_bytes_are_the_documented_layout_and_the_signature_covers_them() {
    let (message, envelope, _) = signed_sample();
    let h = sample_header();
    // Assembled by hand from docs/wire-format.md, "Signed envelope".
    let mut expected = b"RSDS".to_vec();
    expected.extend_from_slice(&2u16.to_le_bytes());
    expected.push(1); // content: message
    expected.push(CHANNEL.len() as u8);
    expected.extend_from_slice(&h.sender.to_le_bytes());
    expected.extend_from_slice(&h.seq.to_le_bytes());
    expected.extend_from_slice(&h.stamp_ns.to_le_bytes());
    expected.extend_from_slice(&(message.len() as u64).to_le_bytes());
    expected.extend_from_slice(&SESSION);
    expected.extend_from_slice(CHANNEL.as_bytes());
    expected.extend_from_slice(&message);
    assert_eq!(expected.len(), ENVELOPE_HEADER_LEN + CHANNEL.len() + message.len());
    let signature = raw_signature(&SEED, &expected);
    expected.extend_from_slice(&signature);
    assert_eq!(envelope, expected);
}

#[test]
fn open_returns_the_fields_and_the_message() {
    let (message, envelope, roster) = signed_sample();
    let signed = open(
        &envelope,
        &roster,
        &Expect { channel: Some(CHANNEL), sender: Some(3), ..Expect::default() },
        &EnvelopeLimits::default(),
    )
    .unwrap();
    let h = sample_header();
    assert_eq!(signed.content, Content::Message);
    assert_eq!((signed.channel, signed.signer, signed.seq, signed.stamp_ns), (CHANNEL, 3, h.seq, h.stamp_ns));
    assert_eq!(signed.body, &message[..]);
    assert_eq!(signed.nbytes, envelope.len());
}

#[test]
fn records_carry_opaque_bytes() {
    let key = SigningKey::from_seed(&SEED);
    let fields = EnvelopeFields {
        content: Content::Record,
        channel: "uav/5/link",
        signer: 5,
        seq: 0,
        stamp_ns: 1,
        session: SESSION,
    };
    for body in [&b""[..], b"{\"frame\": 0}", &[0xff; 300]] {
        let envelope = sign(&fields, body, &key).unwrap();
        let signed = open_default(&envelope, &roster_of(&[(5, &key)])).unwrap();
        assert_eq!((signed.content, signed.body), (Content::Record, body));
    }
}

#[test]
fn anything_but_an_envelope_is_unsigned() {
    let (message, _, roster) = signed_sample();
    for data in [&message[..], b"", b"garbage bytes of a rogue node", b"RSDF"] {
        assert_eq!(
            reason(open_default(data, &roster)),
            AuthFailure::Unsigned,
            "{:?}",
            &data[..data.len().min(8)]
        );
    }
}

#[test]
fn the_roster_decides_who_may_sign() {
    let (_, envelope, _) = signed_sample();
    let other = SigningKey::from_seed(&OTHER_SEED);
    assert_eq!(reason(open_default(&envelope, &roster_of(&[(4, &other)]))), AuthFailure::UnknownSigner);
    // Sender 3 with somebody else's key in the roster: the signature does not verify.
    assert_eq!(reason(open_default(&envelope, &roster_of(&[(3, &other)]))), AuthFailure::BadSignature);
}

#[test]
fn a_forger_without_the_key_is_refused() {
    let (message, _, roster) = signed_sample();
    // A rogue signs sender 3's message with its own key, claiming to be sender 3.
    let forged = sign_message(&message, CHANNEL, &SESSION, &SigningKey::from_seed(&OTHER_SEED)).unwrap();
    assert_eq!(reason(open_default(&forged, &roster)), AuthFailure::BadSignature);
}

#[test]
fn an_unverified_read_states_the_fields_and_checks_only_the_layout() {
    let (message, envelope, _) = signed_sample();
    let (fields, body) = auth::read_unverified(&envelope, auth::DEFAULT_MAX_ENVELOPE_BYTES).unwrap();
    let header = sample_header();
    let expected = EnvelopeFields {
        content: Content::Message,
        channel: CHANNEL,
        signer: header.sender,
        seq: header.seq,
        stamp_ns: header.stamp_ns,
        session: SESSION,
    };
    assert_eq!((fields, body), (expected, message.as_slice()));
    // A forged signature still reads (nothing is verified), and says the same.
    let mut forged = envelope.clone();
    *forged.last_mut().unwrap() ^= 1;
    assert_eq!(auth::read_unverified(&forged, auth::DEFAULT_MAX_ENVELOPE_BYTES).unwrap().0, expected);
    // The layout is checked as `open` checks it.
    let cut = &envelope[..envelope.len() - 1];
    assert!(matches!(
        auth::read_unverified(cut, auth::DEFAULT_MAX_ENVELOPE_BYTES),
        Err(CodecError::Truncated { .. })
    ));
    let small = envelope.len() - 1;
    assert!(matches!(auth::read_unverified(&envelope, small), Err(CodecError::LimitExceeded { .. })));
    assert_eq!(
        reason(auth::read_unverified(&message, auth::DEFAULT_MAX_ENVELOPE_BYTES)),
        AuthFailure::Unsigned
    );
    let mut latin1 = envelope.clone();
    latin1[ENVELOPE_HEADER_LEN] = 0xE9;
    let result = auth::read_unverified(&latin1, auth::DEFAULT_MAX_ENVELOPE_BYTES);
    assert!(matches!(result, Err(CodecError::InvalidMessage(ref e)) if e.contains("UTF-8")), "{result:?}");
}

#[test]
fn the_expected_sender_and_channel_are_checked() {
    let (_, envelope, roster) = signed_sample();
    let limits = EnvelopeLimits::default();
    let as_other = Expect { sender: Some(2), ..Expect::default() };
    assert_eq!(reason(open(&envelope, &roster, &as_other, &limits)), AuthFailure::SenderMismatch);
    let elsewhere = Expect { channel: Some("uav/3/local"), sender: Some(3), ..Expect::default() };
    assert_eq!(reason(open(&envelope, &roster, &elsewhere, &limits)), AuthFailure::WrongChannel);
}

/// An envelope for `message` whose header claims `signer`, signed correctly by `seed`'s key.
fn hand_signed(seed: &[u8; 32], signer: u32, seq: u64, stamp_ns: u64, message: &[u8]) -> Vec<u8> {
    let mut out = b"RSDS".to_vec();
    out.extend_from_slice(&2u16.to_le_bytes());
    out.extend_from_slice(&[1, CHANNEL.len() as u8]);
    out.extend_from_slice(&signer.to_le_bytes());
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(&stamp_ns.to_le_bytes());
    out.extend_from_slice(&(message.len() as u64).to_le_bytes());
    out.extend_from_slice(&SESSION);
    out.extend_from_slice(CHANNEL.as_bytes());
    out.extend_from_slice(message);
    let signature = raw_signature(seed, &out);
    out.extend_from_slice(&signature);
    out
}

#[test]
fn a_validly_signed_message_must_name_its_signer() {
    // Sender 4 signs (with its own, trusted key) a message whose header says sender 3.
    let message = sample_message(Dtype::F32, 0);
    let h = sample_header();
    let four = SigningKey::from_seed(&OTHER_SEED);
    let envelope = hand_signed(&OTHER_SEED, 4, h.seq, h.stamp_ns, &message);
    assert_eq!(reason(open_default(&envelope, &roster_of(&[(4, &four)]))), AuthFailure::SenderMismatch);
    // The right signer, but the envelope's seq is not the message's.
    let envelope = hand_signed(&SEED, 3, h.seq + 1, h.stamp_ns, &message);
    let three = SigningKey::from_seed(&SEED);
    assert!(matches!(
        open_default(&envelope, &roster_of(&[(3, &three)])),
        Err(CodecError::InvalidMessage(_))
    ));
}

#[test]
fn sign_refuses_what_open_would_refuse() {
    let key = SigningKey::from_seed(&SEED);
    let message = sample_message(Dtype::F32, 0);
    let h = sample_header();
    let fields = |channel, signer| EnvelopeFields {
        content: Content::Message,
        channel,
        signer,
        seq: h.seq,
        stamp_ns: h.stamp_ns,
        session: SESSION,
    };
    for (channel, signer, body) in [
        ("", 3, &message[..]),
        (&"x".repeat(256)[..], 3, &message[..]),
        (CHANNEL, 4, &message[..]),
        (CHANNEL, 3, b"nope"),
    ] {
        assert!(matches!(sign(&fields(channel, signer), body, &key), Err(CodecError::Encode(_))));
    }
}

#[test]
fn structural_damage_has_its_own_error_kinds() {
    let (_, envelope, roster) = signed_sample();
    for n in 1..envelope.len() {
        let result = open_default(&envelope[..n], &roster);
        assert!(matches!(result, Err(CodecError::Truncated { .. })), "cut at {n}: {result:?}");
    }
    let mut trailing = envelope.clone();
    trailing.push(0);
    assert!(matches!(open_default(&trailing, &roster), Err(CodecError::InvalidMessage(_))));
    // Version 1 (no session) and any later version are refused, not guessed at.
    for found in [1u16, 3] {
        let mut version = envelope.clone();
        version[4..6].copy_from_slice(&found.to_le_bytes());
        assert!(matches!(
            open_default(&version, &roster),
            Err(CodecError::UnsupportedVersion { found: f, supported: 2 }) if f == found
        ));
    }
    let mut content = envelope.clone();
    content[6] = 9;
    assert!(matches!(open_default(&content, &roster), Err(CodecError::InvalidMessage(_))));
}

#[test]
fn a_huge_announced_body_is_refused_before_any_allocation() {
    let (_, envelope, roster) = signed_sample();
    let mut lying = envelope.clone();
    lying[28..36].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(matches!(open_default(&lying, &roster), Err(CodecError::Truncated { .. })));
    let limits = EnvelopeLimits { max_bytes: envelope.len() - 1, ..EnvelopeLimits::default() };
    let result = open(&envelope, &roster, &Expect::default(), &limits);
    assert!(matches!(result, Err(CodecError::LimitExceeded { .. })), "{result:?}");
}

#[test]
fn the_roster_rejects_keys_that_cannot_be_trusted() {
    let mut roster = Roster::new();
    let key = SigningKey::from_seed(&SEED).public_key();
    roster.insert(1, &key).unwrap();
    assert!(matches!(roster.insert(1, &key), Err(CodecError::InvalidArgument(_))));
    // One key for two senders: either could speak as the other.
    let shared = roster.insert(4, &key);
    assert!(matches!(&shared, Err(CodecError::InvalidArgument(m)) if m.contains("sender 1")), "{shared:?}");
    // The identity point (small order), and y = 2, for which (y² − 1) / (d·y² + 1) has no square root.
    let mut identity = [0u8; 32];
    identity[0] = 1;
    assert!(matches!(roster.insert(2, &identity), Err(CodecError::InvalidArgument(_))));
    let mut not_a_point = [0u8; 32];
    not_a_point[0] = 2;
    assert!(matches!(roster.insert(3, &not_a_point), Err(CodecError::InvalidArgument(_))));
    assert_eq!(roster.senders().collect::<Vec<_>>(), vec![1]);
}

#[test]
fn pem_keys_round_trip() {
    let key = SigningKey::from_seed(&SEED);
    let pem = key.to_pkcs8_pem().unwrap();
    assert!(pem.starts_with("-----BEGIN PRIVATE KEY-----\n"), "{}", &pem[..40]);
    assert_eq!(SigningKey::from_pkcs8_pem(&pem).unwrap().public_key(), key.public_key());
    assert!(matches!(SigningKey::from_pkcs8_pem("not a key"), Err(CodecError::InvalidArgument(_))));
    assert_ne!(SigningKey::generate().public_key(), SigningKey::generate().public_key());
}

/// Sender 3's envelope of the sample message with `seq` and `stamp_ns`.
fn envelope_at(seq: u64, stamp_ns: u64) -> Vec<u8> {
    let key = SigningKey::from_seed(&SEED);
    let fields = EnvelopeFields {
        content: Content::Record,
        channel: CHANNEL,
        signer: 3,
        seq,
        stamp_ns,
        session: SESSION,
    };
    sign(&fields, b"frame", &key).unwrap()
}

const SECOND: u64 = 1_000_000_000;

#[test]
fn the_verifier_accepts_each_envelope_once_and_only_newer_ones() {
    let roster = roster_of(&[(3, &SigningKey::from_seed(&SEED))]);
    let mut verifier = Verifier::new(roster, 2 * SECOND, EnvelopeLimits::default());
    let now = 100 * SECOND;
    let first = envelope_at(5, now);
    verifier.admit(&first, Some(now), &Expect::default()).unwrap();
    assert_eq!(verifier.last_accepted(3), Some((5, now)));
    assert_eq!(reason(verifier.admit(&first, Some(now), &Expect::default())), AuthFailure::Replay);
    for (seq, stamp) in [(4, now + 1), (6, now), (5, now + 1), (6, now - 1)] {
        let envelope = envelope_at(seq, stamp);
        assert_eq!(
            reason(verifier.admit(&envelope, Some(now), &Expect::default())),
            AuthFailure::Replay,
            "{seq} {stamp}"
        );
    }
    verifier.admit(&envelope_at(6, now + 1), Some(now), &Expect::default()).unwrap();
    assert_eq!(verifier.last_accepted(3), Some((6, now + 1)));
}

#[test]
fn the_verifier_rejects_stamps_outside_its_window_on_either_side() {
    let roster = roster_of(&[(3, &SigningKey::from_seed(&SEED))]);
    let mut verifier = Verifier::new(roster, 2 * SECOND, EnvelopeLimits::default());
    let now = 100 * SECOND;
    for (seq, stamp) in [(1, now - 2 * SECOND - 1), (2, now + 2 * SECOND + 1)] {
        let envelope = envelope_at(seq, stamp);
        assert_eq!(reason(verifier.admit(&envelope, Some(now), &Expect::default())), AuthFailure::Stale);
    }
    // A refused envelope leaves no trace: the window's edges are still accepted, in order.
    assert_eq!(verifier.last_accepted(3), None);
    verifier.admit(&envelope_at(1, now - 2 * SECOND), Some(now), &Expect::default()).unwrap();
    verifier.admit(&envelope_at(2, now + 2 * SECOND), Some(now), &Expect::default()).unwrap();
}

#[test]
fn a_receiver_without_a_clock_checks_the_order_per_signer_only() {
    let three = SigningKey::from_seed(&SEED);
    let four = SigningKey::from_seed(&OTHER_SEED);
    let mut verifier =
        Verifier::new(roster_of(&[(3, &three), (4, &four)]), 2 * SECOND, EnvelopeLimits::default());
    // Signer 3 runs far ahead of signer 4: 4's envelopes are not refused for it (no shared clock).
    verifier.admit(&envelope_at(1, 100 * SECOND), None, &Expect::default()).unwrap();
    verifier.admit(&envelope_at(2, 500 * SECOND), None, &Expect::default()).unwrap();
    let record = |seq, stamp_ns| {
        let fields = EnvelopeFields {
            content: Content::Record,
            channel: CHANNEL,
            signer: 4,
            seq,
            stamp_ns,
            session: SESSION,
        };
        sign(&fields, b"x", &four).unwrap()
    };
    verifier.admit(&record(1, 98 * SECOND - 1), None, &Expect::default()).unwrap();
    verifier.admit(&record(2, 98 * SECOND), None, &Expect::default()).unwrap();
    assert_eq!(
        reason(verifier.admit(&record(3, 98 * SECOND), None, &Expect::default())),
        AuthFailure::Replay
    );
    assert_eq!(verifier.last_accepted(3), Some((2, 500 * SECOND)));
}

/// Sender 3's record of `session` at `(seq, stamp_ns)`.
fn record_of_session(session: [u8; 16], seq: u64, stamp_ns: u64) -> Vec<u8> {
    let fields =
        EnvelopeFields { content: Content::Record, channel: CHANNEL, signer: 3, seq, stamp_ns, session };
    sign(&fields, b"frame", &SigningKey::from_seed(&SEED)).unwrap()
}

#[test]
fn an_envelope_of_another_session_is_refused_and_changes_nothing() {
    let roster = roster_of(&[(3, &SigningKey::from_seed(&SEED))]);
    let mut verifier =
        Verifier::new(roster.clone(), 2 * SECOND, EnvelopeLimits::default()).for_session(SESSION);
    let now = 100 * SECOND;
    // A genuine envelope of an earlier run with the same keys, at a perfectly fresh stamp and a later seq.
    let earlier_run = record_of_session(*b"an-earlier-run-0", 9, now);
    assert_eq!(
        reason(verifier.admit(&earlier_run, Some(now), &Expect::default())),
        AuthFailure::WrongSession
    );
    assert_eq!(reason(verifier.admit(&earlier_run, None, &Expect::default())), AuthFailure::WrongSession);
    let unbound = record_of_session(auth::NO_SESSION, 9, now);
    assert_eq!(reason(verifier.admit(&unbound, Some(now), &Expect::default())), AuthFailure::WrongSession);
    assert_eq!(verifier.last_accepted(3), None);
    verifier.admit(&record_of_session(SESSION, 1, now), Some(now), &Expect::default()).unwrap();
    // Stateless, the session is checked when it is asked for, and reported on the envelope.
    let expect = Expect { session: Some(&SESSION), ..Expect::default() };
    let limits = EnvelopeLimits::default();
    assert_eq!(reason(open(&earlier_run, &roster, &expect, &limits)), AuthFailure::WrongSession);
    assert_eq!(open_default(&earlier_run, &roster).unwrap().session, *b"an-earlier-run-0");
}

#[test]
fn a_refused_content_kind_moves_no_replay_counter() {
    let key = SigningKey::from_seed(&SEED);
    let roster = roster_of(&[(3, &key)]);
    let mut verifier = Verifier::new(roster, 2 * SECOND, EnvelopeLimits::default());
    let h = sample_header();
    // Sender 3's own record, signed for its collaboration channel with a later seq than its next message.
    let record = sign(
        &EnvelopeFields {
            content: Content::Record,
            channel: CHANNEL,
            signer: 3,
            seq: h.seq + 5,
            stamp_ns: h.stamp_ns + 5,
            session: SESSION,
        },
        b"not a message",
        &key,
    )
    .unwrap();
    let messages = Expect { content: Some(Content::Message), ..Expect::default() };
    let refused = verifier.admit(&record, Some(h.stamp_ns), &messages);
    assert!(matches!(refused, Err(CodecError::InvalidMessage(_))), "{refused:?}");
    assert_eq!(verifier.last_accepted(3), None);
    let (_, envelope, _) = signed_sample();
    assert_eq!(verifier.admit(&envelope, Some(h.stamp_ns), &messages).unwrap().seq, h.seq);
}

#[test]
fn check_changes_nothing_and_commit_accepts_once() {
    let roster = roster_of(&[(3, &SigningKey::from_seed(&SEED))]);
    let mut verifier = Verifier::new(roster, 2 * SECOND, EnvelopeLimits::default());
    let now = 100 * SECOND;
    let first = envelope_at(1, now);
    let checked = verifier.check(&first, Some(now), &Expect::default()).unwrap();
    assert_eq!(verifier.last_accepted(3), None);
    verifier.check(&first, Some(now), &Expect::default()).unwrap();
    verifier.commit(&checked).unwrap();
    assert_eq!(verifier.last_accepted(3), Some((1, now)));
    assert_eq!(reason(verifier.commit(&checked)), AuthFailure::Replay);
    assert_eq!(reason(verifier.check(&first, Some(now), &Expect::default())), AuthFailure::Replay);
}

#[test]
fn replay_state_is_per_signer_and_survives_refusals() {
    let three = SigningKey::from_seed(&SEED);
    let four = SigningKey::from_seed(&OTHER_SEED);
    let mut verifier =
        Verifier::new(roster_of(&[(3, &three), (4, &four)]), SECOND, EnvelopeLimits::default());
    let record = |signer, key: &SigningKey, seq| {
        let fields = EnvelopeFields {
            content: Content::Record,
            channel: CHANNEL,
            signer,
            seq,
            stamp_ns: seq,
            session: SESSION,
        };
        sign(&fields, b"x", key).unwrap()
    };
    verifier.admit(&record(3, &three, 10), Some(10), &Expect::default()).unwrap();
    verifier.admit(&record(4, &four, 2), Some(10), &Expect::default()).unwrap();
    let mut tampered = record(3, &three, 11);
    let last = tampered.len() - 1;
    tampered[last] ^= 1;
    assert_eq!(reason(verifier.admit(&tampered, Some(10), &Expect::default())), AuthFailure::BadSignature);
    assert_eq!((verifier.last_accepted(3), verifier.last_accepted(4)), (Some((10, 10)), Some((2, 2))));
    verifier.admit(&record(3, &three, 11), Some(10), &Expect::default()).unwrap();
}

#[test]
fn every_single_bit_flip_of_a_signed_message_is_refused() {
    let (_, envelope, roster) = signed_sample();
    for index in 0..envelope.len() {
        for bit in 0..8 {
            let mut flipped = envelope.clone();
            flipped[index] ^= 1 << bit;
            assert!(open_default(&flipped, &roster).is_err(), "bit {bit} of byte {index} went unnoticed");
        }
    }
}

#[test]
fn random_bytes_behind_the_magic_never_verify() {
    let (_, _, roster) = signed_sample();
    let mut rng = Rng::new(17);
    for _ in 0..2000 {
        let mut data = b"RSDS\x02\x00".to_vec();
        let n = rng.below(300);
        data.extend((0..n).map(|_| rng.next_u64() as u8));
        assert!(open_default(&data, &roster).is_err());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn any_changed_byte_is_refused(index in 0usize..1 << 16, value in 1u8..=255) {
        let (_, envelope, roster) = signed_sample();
        let mut changed = envelope.clone();
        let at = index % changed.len();
        changed[at] ^= value;
        prop_assert!(open_default(&changed, &roster).is_err());
    }

    #[test]
    fn arbitrary_input_never_panics(data in proptest::collection::vec(any::<u8>(), 0..512), cut in any::<usize>()) {
        let (_, envelope, roster) = signed_sample();
        let _ = open_default(&data, &roster);
        let mut spliced = envelope[..cut % envelope.len()].to_vec();
        spliced.extend_from_slice(&data);
        prop_assert!(open_default(&spliced, &roster).is_err() || spliced == envelope);
        let mut verifier = Verifier::new(roster, u64::MAX, EnvelopeLimits::default());
        let _ = verifier.admit(&data, Some(0), &Expect { channel: Some(CHANNEL), sender: Some(3), ..Expect::default() });
    }
}
