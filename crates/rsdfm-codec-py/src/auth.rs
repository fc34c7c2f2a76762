//! Bindings of `rsdfm_codec::auth`: signing keys, rosters, signed envelopes and the replay-checking
//! verifier (API: the "Signed envelopes" block of `python/rsdfm/_codec.pyi`).

use crate::{detach, to_py, CodecError};
use pyo3::create_exception;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use rsdfm_codec::auth::{self, Content, EnvelopeFields, EnvelopeLimits, Expect, Roster, Signed};
use rsdfm_codec::{AuthFailure, CodecError as Error};
use std::collections::BTreeMap;
use std::sync::Mutex;

create_exception!(
    rsdfm._codec,
    AuthenticationError,
    CodecError,
    "A signed envelope was refused; `.reason` names the check that failed."
);

/// The Python exception of a refused envelope, with its reason as `.reason`.
pub(crate) fn authentication_error(reason: AuthFailure, text: String) -> PyErr {
    Python::attach(|py| {
        let err = AuthenticationError::new_err(text);
        match err.value(py).setattr("reason", reason.name()) {
            Ok(()) => err,
            Err(setattr_failed) => setattr_failed,
        }
    })
}

/// A sender's Ed25519 private key (its `repr` never shows the secret).
#[pyclass(frozen, module = "rsdfm._codec", name = "SigningKey")]
struct PySigningKey {
    key: auth::SigningKey,
}

#[pymethods]
impl PySigningKey {
    /// A fresh key from the operating system's CSPRNG.
    #[staticmethod]
    fn generate() -> Self {
        PySigningKey { key: auth::SigningKey::generate() }
    }

    /// Reads a PKCS#8 PEM private key.
    #[staticmethod]
    fn from_pem(pem: &str) -> PyResult<Self> {
        Ok(PySigningKey { key: auth::SigningKey::from_pkcs8_pem(pem).map_err(to_py)? })
    }

    /// The key as PKCS#8 PEM text.
    fn to_pem(&self) -> PyResult<String> {
        Ok(self.key.to_pkcs8_pem().map_err(to_py)?.to_string())
    }

    /// The 32-byte public key.
    #[getter]
    fn public_key<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.key.public_key())
    }

    fn __repr__(&self) -> String {
        let public: String = self.key.public_key().iter().map(|b| format!("{b:02x}")).collect();
        format!("SigningKey(public_key={public})")
    }
}

/// The public keys a receiver trusts, by sender id.
#[pyclass(frozen, module = "rsdfm._codec", name = "Roster")]
struct PyRoster {
    roster: Roster,
}

#[pymethods]
impl PyRoster {
    #[new]
    fn new(keys: BTreeMap<u32, Vec<u8>>) -> PyResult<Self> {
        let mut roster = Roster::new();
        for (sender, key) in keys {
            let key: [u8; auth::PUBLIC_KEY_LEN] = key.as_slice().try_into().map_err(|_| {
                to_py(Error::InvalidArgument(format!(
                    "sender {sender}: a public key has {} bytes, got {}",
                    auth::PUBLIC_KEY_LEN,
                    key.len()
                )))
            })?;
            roster.insert(sender, &key).map_err(to_py)?;
        }
        Ok(PyRoster { roster })
    }

    /// Sender ids in increasing order.
    #[getter]
    fn senders(&self) -> Vec<u32> {
        self.roster.senders().collect()
    }

    /// The public key trusted for `sender`, or None.
    fn public_key<'py>(&self, py: Python<'py>, sender: u32) -> Option<Bound<'py, PyBytes>> {
        self.roster.public_key(sender).map(|key| PyBytes::new(py, &key))
    }

    fn __len__(&self) -> usize {
        self.roster.senders().count()
    }

    fn __contains__(&self, sender: u32) -> bool {
        self.roster.public_key(sender).is_some()
    }

    fn __repr__(&self) -> String {
        format!("Roster(senders={:?})", self.roster.senders().collect::<Vec<_>>())
    }
}

/// A verified envelope.
#[pyclass(frozen, module = "rsdfm._codec", name = "Signed")]
struct PySigned {
    #[pyo3(get)]
    content: &'static str,
    #[pyo3(get)]
    channel: String,
    #[pyo3(get)]
    signer: u32,
    #[pyo3(get)]
    seq: u64,
    #[pyo3(get)]
    stamp_ns: u64,
    #[pyo3(get)]
    nbytes: usize,
    session: [u8; auth::SESSION_LEN],
    body: Py<PyBytes>,
    content_kind: Content,
}

impl PySigned {
    fn of(py: Python<'_>, signed: &Signed<'_>) -> Self {
        PySigned {
            content: signed.content.name(),
            channel: signed.channel.to_string(),
            signer: signed.signer,
            seq: signed.seq,
            stamp_ns: signed.stamp_ns,
            nbytes: signed.nbytes,
            session: signed.session,
            body: PyBytes::new(py, signed.body).unbind(),
            content_kind: signed.content,
        }
    }
}

#[pymethods]
impl PySigned {
    /// The body: a wire message (content `"message"`) or the record's bytes (content `"record"`).
    #[getter]
    fn body(&self, py: Python<'_>) -> Py<PyBytes> {
        self.body.clone_ref(py)
    }

    /// The 16-byte session (run id) the envelope was signed for.
    #[getter]
    fn session<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.session)
    }

    fn __repr__(&self) -> String {
        format!(
            "Signed(content={}, channel={}, signer={}, seq={}, stamp_ns={}, nbytes={})",
            self.content, self.channel, self.signer, self.seq, self.stamp_ns, self.nbytes
        )
    }
}

/// A session id from Python bytes: exactly [`auth::SESSION_LEN`] of them.
fn session_of(session: &[u8]) -> PyResult<[u8; auth::SESSION_LEN]> {
    session.try_into().map_err(|_| {
        to_py(Error::InvalidArgument(format!(
            "a session id has {} bytes, got {}",
            auth::SESSION_LEN,
            session.len()
        )))
    })
}

/// `"message"` or `"record"` as the crate's content kind.
fn content_of(name: &str) -> PyResult<Content> {
    match name {
        "message" => Ok(Content::Message),
        "record" => Ok(Content::Record),
        other => {
            Err(to_py(Error::InvalidArgument(format!("content is 'message' or 'record', got '{other}'"))))
        }
    }
}

/// Signs a wire message for `channel` of `session` with its sender's key; returns the envelope.
#[pyfunction]
#[pyo3(signature = (message, channel, key, *, session = &auth::NO_SESSION[..]))]
fn sign_message<'py>(
    py: Python<'py>,
    message: &[u8],
    channel: &str,
    key: &PySigningKey,
    session: &[u8],
) -> PyResult<Bound<'py, PyBytes>> {
    let session = session_of(session)?;
    let envelope = detach(py, || auth::sign_message(message, channel, &session, &key.key)).map_err(to_py)?;
    Ok(PyBytes::new(py, &envelope))
}

/// Signs opaque record bytes for `channel` of `session` as `signer`'s `(seq, stamp_ns)`; returns the
/// envelope.
#[pyfunction]
#[pyo3(signature = (body, *, channel, signer, seq, stamp_ns, key, session = &auth::NO_SESSION[..]))]
#[allow(clippy::too_many_arguments)] // the envelope's fields, each a keyword in Python
fn sign_record<'py>(
    py: Python<'py>,
    body: &[u8],
    channel: &str,
    signer: u32,
    seq: u64,
    stamp_ns: u64,
    key: &PySigningKey,
    session: &[u8],
) -> PyResult<Bound<'py, PyBytes>> {
    let session = session_of(session)?;
    let fields = EnvelopeFields { content: Content::Record, channel, signer, seq, stamp_ns, session };
    let envelope = detach(py, || auth::sign(&fields, body, &key.key)).map_err(to_py)?;
    Ok(PyBytes::new(py, &envelope))
}

fn limits(max_bytes: usize) -> EnvelopeLimits {
    EnvelopeLimits { max_bytes, ..EnvelopeLimits::default() }
}

/// Verifies one envelope against `roster` (no replay state).
#[pyfunction]
#[pyo3(signature = (
    data, roster, *, channel = None, sender = None, session = None, content = None,
    max_bytes = auth::DEFAULT_MAX_ENVELOPE_BYTES
))]
#[allow(clippy::too_many_arguments)] // what is expected of the envelope, each a keyword in Python
fn open_signed(
    py: Python<'_>,
    data: &[u8],
    roster: &PyRoster,
    channel: Option<&str>,
    sender: Option<u32>,
    session: Option<&[u8]>,
    content: Option<&str>,
    max_bytes: usize,
) -> PyResult<PySigned> {
    let session = session.map(session_of).transpose()?;
    let content = content.map(content_of).transpose()?;
    let expect = Expect { channel, sender, session: session.as_ref(), content };
    let signed =
        detach(py, || auth::open(data, &roster.roster, &expect, &limits(max_bytes))).map_err(to_py)?;
    Ok(PySigned::of(py, &signed))
}

/// The fields and body of an envelope as its bytes state them, nothing verified but its layout:
/// `{"content", "channel", "signer", "seq", "stamp_ns", "body"}`.
#[pyfunction]
#[pyo3(signature = (data, *, max_bytes = auth::DEFAULT_MAX_ENVELOPE_BYTES))]
fn envelope_fields<'py>(py: Python<'py>, data: &[u8], max_bytes: usize) -> PyResult<Bound<'py, PyDict>> {
    let (fields, body) = auth::read_unverified(data, max_bytes).map_err(to_py)?;
    let dict = PyDict::new(py);
    dict.set_item("content", fields.content.name())?;
    dict.set_item("channel", fields.channel)?;
    dict.set_item("signer", fields.signer)?;
    dict.set_item("seq", fields.seq)?;
    dict.set_item("stamp_ns", fields.stamp_ns)?;
    dict.set_item("session", PyBytes::new(py, &fields.session))?;
    dict.set_item("body", PyBytes::new(py, body))?;
    Ok(dict)
}

/// A receiver's authentication state for one stream: roster, freshness window, last accepted per signer.
#[pyclass(frozen, module = "rsdfm._codec", name = "Verifier")]
struct PyVerifier {
    inner: Mutex<auth::Verifier>,
}

impl PyVerifier {
    /// Runs `step` on the verifier with the GIL released.
    fn with<T: Send>(
        &self,
        py: Python<'_>,
        step: impl FnOnce(&mut auth::Verifier) -> rsdfm_codec::Result<T> + Send,
    ) -> PyResult<T> {
        detach(py, || {
            let mut verifier =
                self.inner.lock().map_err(|_| Error::InvalidArgument("verifier lock poisoned".into()))?;
            step(&mut verifier)
        })
        .map_err(to_py)
    }
}

#[pymethods]
impl PyVerifier {
    #[new]
    #[pyo3(signature = (roster, *, window_ns, max_bytes = auth::DEFAULT_MAX_ENVELOPE_BYTES, session = None))]
    fn new(roster: &PyRoster, window_ns: u64, max_bytes: usize, session: Option<&[u8]>) -> PyResult<Self> {
        let verifier = auth::Verifier::new(roster.roster.clone(), window_ns, limits(max_bytes));
        let verifier = match session {
            Some(session) => verifier.for_session(session_of(session)?),
            None => verifier,
        };
        Ok(PyVerifier { inner: Mutex::new(verifier) })
    }

    /// Verifies `data` and rejects replays and stale stamps around `now_ns` (without a clock: checks the
    /// order per signer only), then makes it its signer's last.
    #[pyo3(signature = (data, now_ns = None, *, channel = None, sender = None, content = None))]
    fn admit(
        &self,
        py: Python<'_>,
        data: &[u8],
        now_ns: Option<u64>,
        channel: Option<&str>,
        sender: Option<u32>,
        content: Option<&str>,
    ) -> PyResult<PySigned> {
        let content = content.map(content_of).transpose()?;
        let expect = Expect { channel, sender, session: None, content };
        let signed = self.with(py, |verifier| verifier.admit(data, now_ns, &expect))?;
        Ok(PySigned::of(py, &signed))
    }

    /// What `admit` checks, changing nothing: `commit` the envelope once the receiver's own checks of
    /// its body passed too.
    #[pyo3(signature = (data, now_ns = None, *, channel = None, sender = None, content = None))]
    fn check(
        &self,
        py: Python<'_>,
        data: &[u8],
        now_ns: Option<u64>,
        channel: Option<&str>,
        sender: Option<u32>,
        content: Option<&str>,
    ) -> PyResult<PySigned> {
        let content = content.map(content_of).transpose()?;
        let expect = Expect { channel, sender, session: None, content };
        let signed = self.with(py, |verifier| verifier.check(data, now_ns, &expect))?;
        Ok(PySigned::of(py, &signed))
    }

    /// Makes a checked envelope its signer's last (refused as a replay if a newer one came in between).
    fn commit(&self, py: Python<'_>, signed: &PySigned) -> PyResult<()> {
        let view = Signed {
            content: signed.content_kind,
            channel: &signed.channel,
            signer: signed.signer,
            seq: signed.seq,
            stamp_ns: signed.stamp_ns,
            session: signed.session,
            body: &[],
            nbytes: signed.nbytes,
        };
        self.with(py, |verifier| verifier.commit(&view))
    }

    /// `(seq, stamp_ns)` last accepted from `signer`, or None.
    fn last_accepted(&self, signer: u32) -> PyResult<Option<(u64, u64)>> {
        let verifier = self.inner.lock().map_err(|_| CodecError::new_err("verifier lock poisoned"))?;
        Ok(verifier.last_accepted(signer))
    }
}

/// Adds the signed-envelope API to the module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<PySigningKey>()?;
    m.add_class::<PyRoster>()?;
    m.add_class::<PySigned>()?;
    m.add_class::<PyVerifier>()?;
    m.add_function(wrap_pyfunction!(sign_message, m)?)?;
    m.add_function(wrap_pyfunction!(sign_record, m)?)?;
    m.add_function(wrap_pyfunction!(open_signed, m)?)?;
    m.add_function(wrap_pyfunction!(envelope_fields, m)?)?;
    m.add("AuthenticationError", py.get_type::<AuthenticationError>())?;
    m.add("SIGNED_MAGIC", PyBytes::new(py, &auth::SIGNED_MAGIC))?;
    m.add("SIGNED_VERSION", auth::SIGNED_VERSION)?;
    m.add("SESSION_LEN", auth::SESSION_LEN)?;
    m.add("AUTH_REASONS", AuthFailure::ALL.map(AuthFailure::name).to_vec())?;
    Ok(())
}
