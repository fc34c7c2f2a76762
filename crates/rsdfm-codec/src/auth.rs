//! Signed envelopes: a sender's Ed25519 signature over one message, checked against a roster of
//! public keys before anything inside is decoded (the crate's `wire-format.md`, §11 "Signed envelope").
//!
//! ```text
//! envelope header (52 B) | channel (1..=255 B) | body (a wire message or an opaque record) | signature (64 B)
//! ```
//! The signature (RFC 8032 Ed25519, checked with `verify_strict`) covers every byte before it, so the
//! signer, the channel, the sequence number, the stamp, the session and the body are all bound to the
//! key. The channel names the stream the envelope was signed for (`uav/3/collab`), so a message cannot be
//! moved from one stream to another; the session names the run (a swarm's random run id), so an envelope
//! of another run is refused whatever its stamp. [`open`] verifies one envelope without state; a
//! [`Verifier`] also rejects replays and stale stamps, per signer, and moves its state only for an
//! envelope that passed every check.

use crate::error::{AuthFailure, CodecError, Result};
use crate::wire::{self, DecodeLimits};
use ed25519_dalek::pkcs8::spki::der::pem::LineEnding;
use ed25519_dalek::pkcs8::{DecodePrivateKey, EncodePrivateKey, KeypairBytes};
use ed25519_dalek::{Signature, Signer, VerifyingKey};
use std::collections::{BTreeMap, HashMap};

/// The first four bytes of every signed envelope.
pub const SIGNED_MAGIC: [u8; 4] = *b"RSDS";
/// The envelope version this crate writes and reads (version 1 had no session).
pub const SIGNED_VERSION: u16 = 2;
/// Length of the fixed envelope header.
pub const ENVELOPE_HEADER_LEN: usize = 52;
/// Length of a session id.
pub const SESSION_LEN: usize = 16;
/// The session of an envelope bound to no run (what offline tools sign with).
pub const NO_SESSION: [u8; SESSION_LEN] = [0; SESSION_LEN];
/// Length of an Ed25519 signature.
pub const SIGNATURE_LEN: usize = 64;
/// Length of an Ed25519 public key.
pub const PUBLIC_KEY_LEN: usize = 32;
/// Longest channel name in bytes.
pub const MAX_CHANNEL_LEN: usize = 255;
/// Default most bytes of one envelope: the wire format's payload limit (a message at that limit is
/// refused by the signer, as encoders refuse messages beyond the decoder's limits).
pub const DEFAULT_MAX_ENVELOPE_BYTES: usize = 256 << 20;

/// What an envelope carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Content {
    /// A collaboration wire message: [`open`] also verifies it and checks that its header names the
    /// signer, the sequence number and the stamp of the envelope.
    Message = 1,
    /// Application bytes the crate does not interpret (rsdfm's session records are JSON).
    Record = 2,
}

impl Content {
    fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(Content::Message),
            2 => Some(Content::Record),
            _ => None,
        }
    }

    /// `"message"` or `"record"`.
    pub fn name(self) -> &'static str {
        match self {
            Content::Message => "message",
            Content::Record => "record",
        }
    }
}

fn rejected(reason: AuthFailure, detail: impl Into<String>) -> CodecError {
    CodecError::Authentication { reason, detail: detail.into() }
}

/// A sender's Ed25519 private key.
pub struct SigningKey(ed25519_dalek::SigningKey);

impl SigningKey {
    /// A fresh key from the operating system's CSPRNG.
    pub fn generate() -> Self {
        SigningKey(ed25519_dalek::SigningKey::generate(&mut rand_core::OsRng))
    }

    /// The key of a 32-byte RFC 8032 seed (golden vectors; keys of a real swarm come from [`generate`]).
    ///
    /// [`generate`]: SigningKey::generate
    pub fn from_seed(seed: &[u8; 32]) -> Self {
        SigningKey(ed25519_dalek::SigningKey::from_bytes(seed))
    }

    /// Reads a PKCS#8 PEM private key (`-----BEGIN PRIVATE KEY-----`, as `openssl genpkey -algorithm
    /// ed25519` writes).
    pub fn from_pkcs8_pem(pem: &str) -> Result<Self> {
        ed25519_dalek::SigningKey::from_pkcs8_pem(pem)
            .map(SigningKey)
            .map_err(|e| CodecError::InvalidArgument(format!("not an Ed25519 PKCS#8 PEM private key: {e}")))
    }

    /// The key as PKCS#8 v1 PEM (the seed alone, which OpenSSL 3.0 reads too); the text is wiped from
    /// memory when dropped.
    pub fn to_pkcs8_pem(&self) -> Result<zeroize::Zeroizing<String>> {
        // KeypairBytes wipes its copy of the seed on drop.
        let keypair = KeypairBytes { secret_key: self.0.to_bytes(), public_key: None };
        keypair
            .to_pkcs8_pem(LineEnding::LF)
            .map_err(|e| CodecError::InvalidArgument(format!("cannot write the key as PEM: {e}")))
    }

    /// The 32-byte public key that goes into a roster.
    pub fn public_key(&self) -> [u8; PUBLIC_KEY_LEN] {
        self.0.verifying_key().to_bytes()
    }
}

/// The public keys a receiver trusts, by sender id.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Roster {
    keys: BTreeMap<u32, VerifyingKey>,
}

impl Roster {
    /// An empty roster.
    pub fn new() -> Self {
        Roster::default()
    }

    /// Trusts `public_key` for `sender`. Rejects (as [`CodecError::InvalidArgument`]) bytes that are not
    /// a point of the curve, a weak (small-order) key, a second key for the same sender, and a key that
    /// is already another sender's (one key per sender: a key shared by two could speak as either).
    pub fn insert(&mut self, sender: u32, public_key: &[u8; PUBLIC_KEY_LEN]) -> Result<()> {
        let key = VerifyingKey::from_bytes(public_key).map_err(|_| {
            CodecError::InvalidArgument(format!("sender {sender}: not an Ed25519 public key"))
        })?;
        if key.is_weak() {
            return Err(CodecError::InvalidArgument(format!(
                "sender {sender}: weak (small-order) public key"
            )));
        }
        if self.keys.contains_key(&sender) {
            return Err(CodecError::InvalidArgument(format!("sender {sender} has two keys in the roster")));
        }
        if let Some((other, _)) = self.keys.iter().find(|(_, known)| **known == key) {
            return Err(CodecError::InvalidArgument(format!(
                "sender {sender} has the key of sender {other}: one key per sender"
            )));
        }
        self.keys.insert(sender, key);
        Ok(())
    }

    /// Sender ids in increasing order.
    pub fn senders(&self) -> impl Iterator<Item = u32> + '_ {
        self.keys.keys().copied()
    }

    /// The public key trusted for `sender`.
    pub fn public_key(&self, sender: u32) -> Option<[u8; PUBLIC_KEY_LEN]> {
        self.keys.get(&sender).map(VerifyingKey::to_bytes)
    }
}

/// The fields of an envelope, as handed to [`sign`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvelopeFields<'a> {
    pub content: Content,
    /// The stream the envelope is for, e.g. `uav/3/collab` (1..=255 bytes of UTF-8).
    pub channel: &'a str,
    /// The sender id whose key signs.
    pub signer: u32,
    pub seq: u64,
    pub stamp_ns: u64,
    /// The run the envelope belongs to ([`NO_SESSION`]: none).
    pub session: [u8; SESSION_LEN],
}

/// A verified envelope: its fields and its body.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Signed<'a> {
    pub content: Content,
    pub channel: &'a str,
    pub signer: u32,
    pub seq: u64,
    pub stamp_ns: u64,
    pub session: [u8; SESSION_LEN],
    /// The body: for [`Content::Message`] a complete wire message, already verified by
    /// [`wire::decode_header`].
    pub body: &'a [u8],
    /// Size of the whole envelope.
    pub nbytes: usize,
}

/// Signs `body` for `fields` with `key`. Fails with [`CodecError::Encode`] on an empty or overlong
/// channel or an envelope over [`DEFAULT_MAX_ENVELOPE_BYTES`]; for [`Content::Message`] the body must be a
/// valid wire message whose header has the envelope's sender, sequence number and stamp.
pub fn sign(fields: &EnvelopeFields<'_>, body: &[u8], key: &SigningKey) -> Result<Vec<u8>> {
    let channel = fields.channel.as_bytes();
    if channel.is_empty() || channel.len() > MAX_CHANNEL_LEN {
        return Err(CodecError::Encode(format!(
            "channel '{}' must be 1..={MAX_CHANNEL_LEN} bytes of UTF-8",
            fields.channel
        )));
    }
    let total = ENVELOPE_HEADER_LEN + channel.len() + body.len() + SIGNATURE_LEN;
    if total > DEFAULT_MAX_ENVELOPE_BYTES {
        return Err(CodecError::Encode(format!(
            "a signed envelope of {total} bytes is more than the limit of {DEFAULT_MAX_ENVELOPE_BYTES}"
        )));
    }
    if fields.content == Content::Message {
        let header = wire::decode_header(body, &DecodeLimits::DEFAULT)
            .map_err(|e| CodecError::Encode(format!("the body is not a valid wire message: {e}")))?
            .header;
        if (header.sender, header.seq, header.stamp_ns) != (fields.signer, fields.seq, fields.stamp_ns) {
            return Err(CodecError::Encode(format!(
                "the message is (sender {}, seq {}, stamp {}), the envelope (signer {}, seq {}, stamp {})",
                header.sender, header.seq, header.stamp_ns, fields.signer, fields.seq, fields.stamp_ns
            )));
        }
    }
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&SIGNED_MAGIC);
    out.extend_from_slice(&SIGNED_VERSION.to_le_bytes());
    out.push(fields.content as u8);
    out.push(channel.len() as u8);
    out.extend_from_slice(&fields.signer.to_le_bytes());
    out.extend_from_slice(&fields.seq.to_le_bytes());
    out.extend_from_slice(&fields.stamp_ns.to_le_bytes());
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(&fields.session);
    debug_assert_eq!(out.len(), ENVELOPE_HEADER_LEN);
    out.extend_from_slice(channel);
    out.extend_from_slice(body);
    let signature = key.0.sign(&out);
    out.extend_from_slice(&signature.to_bytes());
    Ok(out)
}

/// Signs a wire message for `channel` of `session`: signer, sequence number and stamp are the message
/// header's.
pub fn sign_message(
    message: &[u8],
    channel: &str,
    session: &[u8; SESSION_LEN],
    key: &SigningKey,
) -> Result<Vec<u8>> {
    let header = wire::decode_header(message, &DecodeLimits::DEFAULT)
        .map_err(|e| CodecError::Encode(format!("the body is not a valid wire message: {e}")))?
        .header;
    let fields = EnvelopeFields {
        content: Content::Message,
        channel,
        signer: header.sender,
        seq: header.seq,
        stamp_ns: header.stamp_ns,
        session: *session,
    };
    sign(&fields, message, key)
}

/// What a receiver requires of an envelope besides a valid signature; `None` accepts any.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Expect<'a> {
    /// The channel it was received on.
    pub channel: Option<&'a str>,
    /// The sender it was received from (e.g. named by the transport's key).
    pub sender: Option<u32>,
    /// The run it must belong to.
    pub session: Option<&'a [u8; SESSION_LEN]>,
    /// What it must carry (what the channel carries).
    pub content: Option<Content>,
}

/// The limits [`open`] enforces before it reads anything.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvelopeLimits {
    /// Most bytes of one envelope.
    pub max_bytes: usize,
    /// Limits of the wire message inside a [`Content::Message`] envelope.
    pub message: DecodeLimits,
}

impl Default for EnvelopeLimits {
    fn default() -> Self {
        EnvelopeLimits { max_bytes: DEFAULT_MAX_ENVELOPE_BYTES, message: DecodeLimits::DEFAULT }
    }
}

fn le_u64(bytes: &[u8]) -> u64 {
    let mut word = [0u8; 8];
    word.copy_from_slice(&bytes[..8]);
    u64::from_le_bytes(word)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// An envelope split along its layout, nothing of it verified: the fields as its bytes state them.
struct Frame<'a> {
    content: Content,
    /// The channel's bytes (UTF-8 is checked after the signature, as the body is).
    channel: &'a [u8],
    signer: u32,
    seq: u64,
    stamp_ns: u64,
    session: [u8; SESSION_LEN],
    body: &'a [u8],
    /// Every byte before the signature: what it covers.
    signed: &'a [u8],
    signature: [u8; SIGNATURE_LEN],
}

/// Checks the size limit `max_bytes`, the magic (anything else, a plain wire message included, is
/// [`AuthFailure::Unsigned`]), the version and the layout of an envelope, and splits it.
fn frame(data: &[u8], max_bytes: usize) -> Result<Frame<'_>> {
    if data.len() > max_bytes {
        return Err(CodecError::limit(format!("a {}-byte envelope", data.len()), max_bytes));
    }
    let prefix = &data[..data.len().min(SIGNED_MAGIC.len())];
    if !SIGNED_MAGIC.starts_with(prefix) || data.is_empty() {
        let what = if wire::MAGIC.starts_with(prefix) && !prefix.is_empty() {
            "an unsigned wire message"
        } else {
            "bytes that do not start with the signed-envelope magic"
        };
        return Err(rejected(AuthFailure::Unsigned, format!("{what} ({} bytes)", data.len())));
    }
    if data.len() < ENVELOPE_HEADER_LEN {
        return Err(CodecError::Truncated {
            what: "the envelope header".to_string(),
            offset: 0,
            needed: ENVELOPE_HEADER_LEN as u64,
            available: data.len(),
        });
    }
    let version = u16::from_le_bytes([data[4], data[5]]);
    if version != SIGNED_VERSION {
        return Err(CodecError::UnsupportedVersion { found: version, supported: SIGNED_VERSION });
    }
    let content = Content::from_code(data[6])
        .ok_or_else(|| CodecError::InvalidMessage(format!("unknown envelope content code {}", data[6])))?;
    let channel_len = usize::from(data[7]);
    if channel_len == 0 {
        return Err(CodecError::InvalidMessage("the envelope names an empty channel".to_string()));
    }
    let signer = u32::from_le_bytes([data[8], data[9], data[10], data[11]]);
    let seq = le_u64(&data[12..]);
    let stamp_ns = le_u64(&data[20..]);
    let body_len = le_u64(&data[28..]);
    let mut session = [0u8; SESSION_LEN];
    session.copy_from_slice(&data[36..ENVELOPE_HEADER_LEN]);
    // Every length is bounded by the bytes present (themselves under `max_bytes`): no overflow below.
    let available = data.len() - ENVELOPE_HEADER_LEN;
    let total = usize::try_from(body_len)
        .ok()
        .filter(|&n| n <= available)
        .map(|n| ENVELOPE_HEADER_LEN + channel_len + n + SIGNATURE_LEN)
        .ok_or_else(|| CodecError::Truncated {
            what: "the body the envelope announces".to_string(),
            offset: ENVELOPE_HEADER_LEN,
            needed: body_len,
            available,
        })?;
    if data.len() < total {
        return Err(CodecError::Truncated {
            what: "the envelope".to_string(),
            offset: 0,
            needed: total as u64,
            available: data.len(),
        });
    }
    if data.len() > total {
        return Err(CodecError::InvalidMessage(format!(
            "{} bytes after the end of the envelope ({total} bytes)",
            data.len() - total
        )));
    }
    let (signed, signature) = data.split_at(total - SIGNATURE_LEN);
    let (channel, body) = signed[ENVELOPE_HEADER_LEN..].split_at(channel_len);
    let signature = signature.try_into().expect("the last SIGNATURE_LEN bytes");
    Ok(Frame { content, channel, signer, seq, stamp_ns, session, body, signed, signature })
}

/// The envelope's channel as text.
fn channel_text(channel: &[u8]) -> Result<&str> {
    std::str::from_utf8(channel)
        .map_err(|_| CodecError::InvalidMessage("the envelope's channel is not UTF-8".to_string()))
}

/// Verifies one envelope against `roster` and returns its fields and body. Checks, in order: the size
/// limit; the magic (anything else, a plain wire message included, is [`AuthFailure::Unsigned`]), the
/// version and the structure; the signer is in the roster; the expected sender, channel, session and
/// content; the signature over every byte before it; for a message body, the wire message itself and
/// that its header matches the envelope. Nothing of the body is read before the signature has been
/// verified.
pub fn open<'a>(
    data: &'a [u8],
    roster: &Roster,
    expect: &Expect<'_>,
    limits: &EnvelopeLimits,
) -> Result<Signed<'a>> {
    let Frame { content, channel, signer, seq, stamp_ns, session, body, signed, signature } =
        frame(data, limits.max_bytes)?;
    let key = roster.keys.get(&signer).ok_or_else(|| {
        rejected(AuthFailure::UnknownSigner, format!("sender {signer} is not in the roster"))
    })?;
    if let Some(expected) = expect.sender.filter(|&s| s != signer) {
        return Err(rejected(
            AuthFailure::SenderMismatch,
            format!("signed by sender {signer}, received as sender {expected}'s"),
        ));
    }
    if let Some(expected) = expect.channel.filter(|&c| c.as_bytes() != channel) {
        return Err(rejected(
            AuthFailure::WrongChannel,
            format!("signed for channel '{}', received on '{expected}'", String::from_utf8_lossy(channel)),
        ));
    }
    if let Some(expected) = expect.session.filter(|&s| *s != session) {
        return Err(rejected(
            AuthFailure::WrongSession,
            format!("signed for session {}, this is session {}", hex(&session), hex(expected)),
        ));
    }
    if let Some(expected) = expect.content.filter(|&c| c != content) {
        return Err(CodecError::InvalidMessage(format!(
            "a {} envelope where a {} is expected",
            content.name(),
            expected.name()
        )));
    }
    key.verify_strict(signed, &Signature::from_bytes(&signature)).map_err(|_| {
        rejected(
            AuthFailure::BadSignature,
            format!("the signature does not verify with sender {signer}'s key"),
        )
    })?;
    let channel = channel_text(channel)?;
    if content == Content::Message {
        let header = wire::decode_header(body, &limits.message)?.header;
        if header.sender != signer {
            return Err(rejected(
                AuthFailure::SenderMismatch,
                format!("signed by sender {signer}, the message says sender {}", header.sender),
            ));
        }
        if (header.seq, header.stamp_ns) != (seq, stamp_ns) {
            return Err(CodecError::InvalidMessage(format!(
                "the envelope says (seq {seq}, stamp {stamp_ns}), the message (seq {}, stamp {})",
                header.seq, header.stamp_ns
            )));
        }
    }
    Ok(Signed { content, channel, signer, seq, stamp_ns, session, body, nbytes: data.len() })
}

/// The fields and body of an envelope as its bytes state them, with nothing verified but its layout
/// (the checks of [`open`] up to the structure, and a UTF-8 channel): what a tool shows of an envelope
/// it has no roster for. Nothing in it is to be trusted; [`open`] is what a receiver calls.
pub fn read_unverified(data: &[u8], max_bytes: usize) -> Result<(EnvelopeFields<'_>, &[u8])> {
    let Frame { content, channel, signer, seq, stamp_ns, session, body, .. } = frame(data, max_bytes)?;
    let fields = EnvelopeFields { content, channel: channel_text(channel)?, signer, seq, stamp_ns, session };
    Ok((fields, body))
}

/// A receiver's authentication state for one stream: the roster, the freshness window, the session it
/// belongs to and, per signer, the `(seq, stamp_ns)` of the last envelope it accepted. Nothing is shared
/// between signers: what one signer sends can never make another's envelopes refused.
#[derive(Debug, Clone)]
pub struct Verifier {
    roster: Roster,
    window_ns: u64,
    limits: EnvelopeLimits,
    session: Option<[u8; SESSION_LEN]>,
    last: HashMap<u32, (u64, u64)>,
}

impl Verifier {
    /// A verifier whose freshness window is `window_ns` wide on either side of the receiver's clock,
    /// accepting envelopes of any session.
    pub fn new(roster: Roster, window_ns: u64, limits: EnvelopeLimits) -> Self {
        Verifier { roster, window_ns, limits, session: None, last: HashMap::new() }
    }

    /// The same verifier, accepting envelopes of `session` only ([`AuthFailure::WrongSession`] else).
    pub fn for_session(self, session: [u8; SESSION_LEN]) -> Self {
        Verifier { session: Some(session), ..self }
    }

    /// [`open`]s `data` (with this verifier's session), then rejects it unless both its sequence number
    /// and its stamp are greater than those of the last envelope accepted from its signer
    /// ([`AuthFailure::Replay`]) and, when the receiver has a clock, its stamp is within the window of
    /// `now_ns` ([`AuthFailure::Stale`]). A receiver without a clock checks the order per signer only:
    /// the session is what ties its envelopes to now. Changes nothing: [`commit`] does.
    ///
    /// [`commit`]: Verifier::commit
    pub fn check<'a>(&self, data: &'a [u8], now_ns: Option<u64>, expect: &Expect<'_>) -> Result<Signed<'a>> {
        let expect = Expect { session: self.session.as_ref().or(expect.session), ..*expect };
        let signed = open(data, &self.roster, &expect, &self.limits)?;
        self.check_order(&signed)?;
        if let Some(now) = now_ns.filter(|&now| signed.stamp_ns.abs_diff(now) > self.window_ns) {
            return Err(rejected(
                AuthFailure::Stale,
                format!(
                    "stamp {} is more than {} ns from the receiver's clock {now}",
                    signed.stamp_ns, self.window_ns
                ),
            ));
        }
        Ok(signed)
    }

    fn check_order(&self, signed: &Signed<'_>) -> Result<()> {
        match self.last.get(&signed.signer) {
            Some(&(seq, stamp_ns)) if signed.seq <= seq || signed.stamp_ns <= stamp_ns => Err(rejected(
                AuthFailure::Replay,
                format!(
                    "sender {} (seq {}, stamp {}) is not newer than the last accepted (seq {seq}, stamp {stamp_ns})",
                    signed.signer, signed.seq, signed.stamp_ns
                ),
            )),
            _ => Ok(()),
        }
    }

    /// Makes a [`check`]ed envelope its signer's last, once the receiver has accepted it too (its own
    /// checks of the body passed); [`AuthFailure::Replay`] if a newer one was committed in between.
    ///
    /// [`check`]: Verifier::check
    pub fn commit(&mut self, signed: &Signed<'_>) -> Result<()> {
        self.check_order(signed)?;
        self.last.insert(signed.signer, (signed.seq, signed.stamp_ns));
        Ok(())
    }

    /// [`check`] then [`commit`]: for a receiver that has no checks of its own after the crate's.
    ///
    /// [`check`]: Verifier::check
    /// [`commit`]: Verifier::commit
    pub fn admit<'a>(
        &mut self,
        data: &'a [u8],
        now_ns: Option<u64>,
        expect: &Expect<'_>,
    ) -> Result<Signed<'a>> {
        let signed = self.check(data, now_ns, expect)?;
        self.commit(&signed)?;
        Ok(signed)
    }

    /// The `(seq, stamp_ns)` last accepted from `signer`.
    pub fn last_accepted(&self, signer: u32) -> Option<(u64, u64)> {
        self.last.get(&signer).copied()
    }
}
