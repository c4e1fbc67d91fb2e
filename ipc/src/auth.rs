//! One authority for the safety state: the supervisor signs every [`SafetyState`] it
//! publishes with an Ed25519 key made at its start, and every consumer (kernel, drive
//! and steering bridges) verifies it before obeying.
//!
//! Why a signature and not only iceoryx2's limits: the `safety` service is created by
//! the supervisor before anything else and allows one publisher besides it only so an
//! intruder is seen and named (docs/ipc.md), but shared memory of the stack's user can
//! be written by any process of that user. A signature is a check each consumer makes
//! on the bytes it obeys; it holds whatever wrote them. Only the supervisor holds the
//! private key (made non-dumpable, it cannot be read from `/proc` by the same user);
//! the public key is no secret and travels in the environment
//! ([`PUBLIC_KEY_ENV`]) of the processes the supervisor starts.
//!
//! What is signed: a domain tag, SHA-256 of the instance name (a state of one stack
//! is refused by another) and every field but the signature, little-endian. A consumer
//! also refuses a replay: `seq` must grow and `epoch` must not go back.
//!
//! Verification is bounded (no allocation, about 30-60 us; `benches`), so the kernel
//! verifies every safety sample inside its loop.

use ed25519_dalek::{Signature, Signer, SigningKey, Verifier, VerifyingKey};
use sha2::{Digest, Sha256};

use crate::msg::SafetyState;

/// Environment variable carrying the supervisor's public key (64 hex digits).
pub const PUBLIC_KEY_ENV: &str = "FIELDCTL_SAFETY_KEY";

const DOMAIN: &[u8; 16] = b"fieldctl.safety2";
/// Domain tag + instance hash + the signed fields.
const MSG_LEN: usize = 16 + 32 + 40;

/// Why a safety state or key was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error(
        "no safety public key: {PUBLIC_KEY_ENV} is not set (the supervisor sets it for the processes it starts)"
    )]
    NoKey,
    #[error("bad safety public key in {PUBLIC_KEY_ENV}: {0}")]
    BadKey(&'static str),
    #[error(
        "safety state seq {seq} epoch {epoch}: signature does not verify (not this run's supervisor)"
    )]
    BadSignature { seq: u64, epoch: u64 },
    #[error(
        "safety state seq {seq} epoch {epoch}: replayed (newest verified seq {newest_seq} epoch {newest_epoch})"
    )]
    Replayed {
        seq: u64,
        epoch: u64,
        newest_seq: u64,
        newest_epoch: u64,
    },
    #[error("no randomness for the safety key: {0}")]
    NoEntropy(String),
}

fn instance_hash(instance: &str) -> [u8; 32] {
    Sha256::digest(instance.as_bytes()).into()
}

fn signed_bytes(inst: &[u8; 32], s: &SafetyState) -> [u8; MSG_LEN] {
    let mut b = [0u8; MSG_LEN];
    b[..16].copy_from_slice(DOMAIN);
    b[16..48].copy_from_slice(inst);
    let f = &mut b[48..];
    f[0..8].copy_from_slice(&s.seq.to_le_bytes());
    f[8..16].copy_from_slice(&s.issued_mono_ns.to_le_bytes());
    f[16..24].copy_from_slice(&s.epoch.to_le_bytes());
    f[24..28].copy_from_slice(&s.detail.to_le_bytes());
    f[28..32].copy_from_slice(&s.issuer_id.to_le_bytes());
    f[32] = s.mode;
    f[33] = s.reason;
    f[34] = s.latched;
    f[35] = s.issuer_role;
    f[36..40].copy_from_slice(&s.fault_reset_seq.to_le_bytes());
    b
}

/// The supervisor's side: holds the private key.
pub struct SafetySigner {
    key: SigningKey,
    inst: [u8; 32],
}

impl core::fmt::Debug for SafetySigner {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SafetySigner")
            .field("public", &self.public_hex())
            .finish_non_exhaustive()
    }
}

impl SafetySigner {
    /// A fresh key from the kernel's random source (getrandom(2)).
    pub fn generate(instance: &str) -> Result<Self, AuthError> {
        let mut seed = [0u8; 32];
        let mut got = 0;
        while got < seed.len() {
            // SAFETY: the pointer and length describe the unfilled tail of `seed`.
            let n =
                unsafe { libc::getrandom(seed[got..].as_mut_ptr().cast(), seed.len() - got, 0) };
            if n < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(AuthError::NoEntropy(e.to_string()));
            }
            got += n as usize;
        }
        Ok(Self::from_seed(instance, seed))
    }

    /// A key from a fixed seed (tests, benches).
    pub fn from_seed(instance: &str, seed: [u8; 32]) -> Self {
        Self {
            key: SigningKey::from_bytes(&seed),
            inst: instance_hash(instance),
        }
    }

    /// Signs `s` in place (fills `signature`).
    pub fn sign(&self, s: &mut SafetyState) {
        s.signature = self.key.sign(&signed_bytes(&self.inst, s)).to_bytes();
    }

    /// The public key as 64 lower-case hex digits (for [`PUBLIC_KEY_ENV`]).
    pub fn public_hex(&self) -> String {
        self.key
            .verifying_key()
            .as_bytes()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }

    /// A verifier of this key (tests).
    pub fn verifier(&self, instance: &str) -> SafetyVerifier {
        SafetyVerifier::new(self.key.verifying_key(), instance)
    }
}

/// A consumer's side: the public key and what it verified last.
#[derive(Debug, Clone)]
pub struct SafetyVerifier {
    key: VerifyingKey,
    inst: [u8; 32],
    newest: Option<(u64, u64)>,
}

impl SafetyVerifier {
    fn new(key: VerifyingKey, instance: &str) -> Self {
        Self {
            key,
            inst: instance_hash(instance),
            newest: None,
        }
    }

    /// From 64 hex digits.
    pub fn from_hex(hex: &str, instance: &str) -> Result<Self, AuthError> {
        let hex = hex.trim();
        if hex.len() != 64 {
            return Err(AuthError::BadKey("expected 64 hex digits"));
        }
        let mut b = [0u8; 32];
        for (i, out) in b.iter_mut().enumerate() {
            *out = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)
                .map_err(|_| AuthError::BadKey("not hexadecimal"))?;
        }
        let key = VerifyingKey::from_bytes(&b)
            .map_err(|_| AuthError::BadKey("not an Ed25519 public key"))?;
        if key.is_weak() {
            return Err(AuthError::BadKey("weak Ed25519 public key"));
        }
        Ok(Self::new(key, instance))
    }

    /// From [`PUBLIC_KEY_ENV`].
    pub fn from_env(instance: &str) -> Result<Self, AuthError> {
        match std::env::var(PUBLIC_KEY_ENV) {
            Ok(h) => Self::from_hex(&h, instance),
            Err(_) => Err(AuthError::NoKey),
        }
    }

    /// Verifies `s`: signed by the key for this instance, newer than every state
    /// verified before. Bounded time, no allocation. State is only updated on success.
    pub fn verify(&mut self, s: &SafetyState) -> Result<(), AuthError> {
        let sig = Signature::from_bytes(&s.signature);
        self.key
            .verify(&signed_bytes(&self.inst, s), &sig)
            .map_err(|_| AuthError::BadSignature {
                seq: s.seq,
                epoch: s.epoch,
            })?;
        if let Some((seq, epoch)) = self.newest
            && (s.seq <= seq || s.epoch < epoch)
        {
            return Err(AuthError::Replayed {
                seq: s.seq,
                epoch: s.epoch,
                newest_seq: seq,
                newest_epoch: epoch,
            });
        }
        self.newest = Some((s.seq, s.epoch));
        Ok(())
    }

    /// The newest verified (seq, epoch).
    pub fn newest(&self) -> Option<(u64, u64)> {
        self.newest
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::SafetyMode;

    fn state(seq: u64, epoch: u64, armed: bool) -> SafetyState {
        SafetyState {
            seq,
            epoch,
            issued_mono_ns: 1_000 + seq,
            mode: if armed {
                SafetyMode::Armed as u8
            } else {
                SafetyMode::SafeStopped as u8
            },
            ..Default::default()
        }
    }

    #[test]
    fn a_signed_state_verifies_and_any_changed_byte_is_refused() {
        let signer = SafetySigner::from_seed("a", [7; 32]);
        let mut v = SafetyVerifier::from_hex(&signer.public_hex(), "a").unwrap();
        let mut s = state(1, 1, true);
        signer.sign(&mut s);
        assert_eq!(v.verify(&s), Ok(()));
        // every signed field matters
        let edits: [fn(&mut SafetyState); 10] = [
            |s| s.seq += 1,
            |s| s.issued_mono_ns += 1,
            |s| s.epoch += 1,
            |s| s.detail ^= 1,
            |s| s.issuer_id ^= 1,
            |s| s.mode ^= 1,
            |s| s.reason ^= 1,
            |s| s.latched ^= 1,
            |s| s.issuer_role ^= 1,
            |s| s.fault_reset_seq ^= 1,
        ];
        for (i, e) in edits.iter().enumerate() {
            let mut t = state(10 + i as u64, 1, true);
            signer.sign(&mut t);
            e(&mut t);
            assert!(
                matches!(v.verify(&t), Err(AuthError::BadSignature { .. })),
                "edit {i} not detected"
            );
        }
        let mut t = state(30, 1, true);
        signer.sign(&mut t);
        t.signature[5] ^= 0x10;
        assert!(matches!(v.verify(&t), Err(AuthError::BadSignature { .. })));
    }

    #[test]
    fn another_key_another_instance_and_unsigned_are_refused() {
        let signer = SafetySigner::from_seed("a", [7; 32]);
        let other = SafetySigner::from_seed("a", [8; 32]);
        let other_inst = SafetySigner::from_seed("b", [7; 32]);
        let mut v = signer.verifier("a");
        let mut s = state(1, 1, true);
        other.sign(&mut s);
        assert!(v.verify(&s).is_err());
        other_inst.sign(&mut s);
        assert!(v.verify(&s).is_err(), "a state of another instance");
        let unsigned = state(2, 2, true);
        assert!(v.verify(&unsigned).is_err());
        assert_eq!(v.newest(), None, "failures change nothing");
    }

    #[test]
    fn replays_and_older_epochs_are_refused() {
        let signer = SafetySigner::from_seed("a", [7; 32]);
        let mut v = signer.verifier("a");
        let mut armed = state(5, 3, true);
        signer.sign(&mut armed);
        let mut stop = state(6, 4, false);
        signer.sign(&mut stop);
        v.verify(&armed).unwrap();
        v.verify(&stop).unwrap();
        // the earlier genuine Armed, replayed after the stop
        assert_eq!(
            v.verify(&armed),
            Err(AuthError::Replayed {
                seq: 5,
                epoch: 3,
                newest_seq: 6,
                newest_epoch: 4
            })
        );
        assert!(v.verify(&stop).is_err(), "the same sample twice");
        let mut older_epoch = state(7, 3, true);
        signer.sign(&mut older_epoch);
        assert!(v.verify(&older_epoch).is_err());
        let mut next = state(7, 4, false);
        signer.sign(&mut next);
        assert_eq!(v.verify(&next), Ok(()));
    }

    #[test]
    fn bad_keys_are_named() {
        assert_eq!(
            SafetyVerifier::from_hex("ab", "a").unwrap_err(),
            AuthError::BadKey("expected 64 hex digits")
        );
        assert_eq!(
            SafetyVerifier::from_hex(&"zz".repeat(32), "a").unwrap_err(),
            AuthError::BadKey("not hexadecimal")
        );
        // the identity point is a weak key
        let mut weak = "01".to_string();
        weak.push_str(&"00".repeat(31));
        assert!(SafetyVerifier::from_hex(&weak, "a").is_err());
        let g = SafetySigner::generate("a").unwrap();
        let g2 = SafetySigner::generate("a").unwrap();
        assert_ne!(g.public_hex(), g2.public_hex());
    }
}
