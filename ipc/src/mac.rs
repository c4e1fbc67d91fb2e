//! Message authentication on every service: only a holder of this run's key can
//! publish a sample that any fieldctl process acts on.
//!
//! Why: iceoryx2's shared memory of an instance can be opened, published on and even
//! written in place by any process of the same user. The safety state alone was signed
//! (`crate::auth`); a same-user process could still publish drive, steering and pump
//! commands or sensor samples that the bridges and the kernel obeyed. Now every sample
//! of every service carries a [`MsgAuth`] user header, and [`crate::ports`] seals every
//! send and verifies every receive, so the check sits in the last process before the
//! device, for every input.
//!
//! - **Key.** The supervisor makes a 256-bit run key (getrandom(2)) at start and hands
//!   it to each child through an inherited pipe ([`RunKey::hand_to`]: the child reads
//!   it from the descriptor named in [`KEY_FD_ENV`], then closes it). Never argv or the
//!   environment, which `/proc/<pid>/{cmdline,environ}` shows to the same user. A child
//!   makes itself non-dumpable ([`take_inherited`]) before it reads the key, so its
//!   memory and descriptors cannot be read through `/proc` or ptrace by the same user.
//! - **Per service.** Each service has its own key, HMAC-SHA-256(run key, domain tag ||
//!   service name): a sample sealed for one service is refused on every other.
//! - **Tag.** HMAC-SHA-256(service key, writer || stamp || payload bytes), truncated to
//!   128 bits (RFC 2104 §5; HMAC-SHA-256-128 as in RFC 4868). `writer` is a random
//!   64-bit id per publisher and `stamp` its CLOCK_MONOTONIC send time, strictly
//!   growing per writer.
//! - **Replay.** A verifier keeps the last stamp of up to [`MAX_WRITERS`] writers per
//!   service: a stamp not newer than the writer's last is a replay; a stamp ahead of
//!   the receiver's clock is impossible on one host; a stamp older than [`MAX_AGE_NS`]
//!   (wall) is stale (an old capture, or the history sample of a long-silent
//!   publisher): refused, counted apart, not an intrusion.
//! - **Refused.** A refused sample is never returned to the caller. Bad tags, replays
//!   and future stamps count as intrusions, process-wide ([`intrusions`],
//!   [`last_intrusion_ns`]); every heartbeat the process sends then carries
//!   `health::FORGED_INPUT` for [`INTRUSION_HOLD_NS`] with the count and the service
//!   (`ports::send` fills them in), and the supervisor latches a stop naming both.
//!
//! Cost (2-core test VM, release, `cargo bench --bench msg_mac`): docs/latency.md.
//! What this does not cover: root, and code running as one of the stack's processes
//! (they hold the key). docs/ipc.md, "Message authentication", states the threat model.

use core::cell::Cell;
use std::io::Read as _;
use std::os::fd::{AsRawFd as _, FromRawFd as _, OwnedFd};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};

use hmac::{Hmac, Mac as _};
use iceoryx2::prelude::ZeroCopySend;
use sha2::Sha256;

use crate::msg::Heartbeat;

/// Environment variable naming the descriptor a child reads its run key from (only the
/// number travels in the environment, never the key).
pub const KEY_FD_ENV: &str = "FIELDCTL_RUN_KEY_FD";
/// The descriptor number a child receives its key on.
pub const CHILD_KEY_FD: i32 = 3;
/// Run key length, bytes.
pub const KEY_LEN: usize = 32;
/// Tag length, bytes (HMAC-SHA-256 truncated to 128 bits).
pub const TAG_LEN: usize = 16;
/// Writers remembered per service (a hot swap has two at once; a restart a third).
pub const MAX_WRITERS: usize = 4;
/// A sample older than this (wall ns, send to receive) is stale: refused, not an
/// intrusion. Far above any IPC delay; far below the age at which a capture is useful.
pub const MAX_AGE_NS: u64 = 2_000_000_000;
/// Slack for a stamp ahead of the receiver's clock (one host, one clock: only the
/// read order of two cores).
pub const FUTURE_SLACK_NS: u64 = 1_000_000;
/// How long after the last intrusion a heartbeat says `FORGED_INPUT`, wall ns.
pub const INTRUSION_HOLD_NS: u64 = 2_000_000_000;

const DOMAIN: &[u8] = b"fieldctl.mac.v1\0";

/// The user header of every sample on every fieldctl service.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("fieldctl.MsgAuth.v1")]
pub struct MsgAuth {
    /// Random id of the sending publisher (per publisher created).
    pub writer: u64,
    /// CLOCK_MONOTONIC when it was sealed, ns; strictly growing per writer.
    pub stamp_mono_ns: u64,
    /// HMAC-SHA-256-128 of writer, stamp and the payload under the service's key.
    pub tag: [u8; TAG_LEN],
}

/// Why no key, or a bad handoff.
#[derive(Debug, thiserror::Error)]
pub enum MacError {
    #[error(
        "no run key: {KEY_FD_ENV} is not set (the supervisor hands every process it starts its key on an inherited descriptor; start this process under the supervisor)"
    )]
    NoKey,
    #[error("{KEY_FD_ENV}={0:?} is not a descriptor number")]
    BadFd(String),
    #[error("reading the run key from descriptor {fd}: {detail}")]
    Read { fd: i32, detail: String },
    #[error("handing the run key to a child: {0}")]
    Handoff(String),
    #[error("no randomness for the run key: {0}")]
    NoEntropy(String),
}

/// Why a sample was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// The tag does not verify: not sealed with this run's key for this service, or
    /// changed since.
    BadTag,
    /// A stamp not newer than the writer's last: a captured sample sent again.
    Replay { stamp: u64, last: u64 },
    /// A stamp ahead of this host's clock.
    Future { ahead_ns: u64 },
    /// More live writers than [`MAX_WRITERS`] on one service.
    TooManyWriters,
    /// Older than [`MAX_AGE_NS`]: not an intrusion.
    Stale { age_ns: u64 },
}

impl Refusal {
    /// Counts as an intrusion (latches a stop), unlike a stale sample.
    pub fn is_intrusion(self) -> bool {
        !matches!(self, Refusal::Stale { .. })
    }
}

impl core::fmt::Display for Refusal {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Refusal::BadTag => write!(f, "tag does not verify (not sealed with this run's key)"),
            Refusal::Replay { stamp, last } => {
                write!(
                    f,
                    "replayed: stamp {stamp} not after the writer's last {last}"
                )
            }
            Refusal::Future { ahead_ns } => write!(f, "stamp {ahead_ns} ns ahead of this host"),
            Refusal::TooManyWriters => write!(f, "more than {MAX_WRITERS} live writers"),
            Refusal::Stale { age_ns } => write!(f, "stale: sealed {age_ns} ns ago"),
        }
    }
}

/// Fills `buf` from getrandom(2).
pub fn random_bytes(buf: &mut [u8]) -> Result<(), std::io::Error> {
    let mut got = 0;
    while got < buf.len() {
        // SAFETY: the pointer and length describe the unfilled tail of `buf`.
        let n = unsafe { libc::getrandom(buf[got..].as_mut_ptr().cast(), buf.len() - got, 0) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return Err(e);
        }
        got += n as usize;
    }
    Ok(())
}

type HmacSha256 = Hmac<Sha256>;

/// The run key. Zeroed on drop; `Debug` does not show it.
pub struct RunKey {
    bytes: [u8; KEY_LEN],
}

impl core::fmt::Debug for RunKey {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("RunKey").finish_non_exhaustive()
    }
}

impl Drop for RunKey {
    fn drop(&mut self) {
        // SAFETY: a volatile write of the key's own bytes, so the zeroing is kept.
        unsafe { core::ptr::write_volatile(&mut self.bytes, [0; KEY_LEN]) };
    }
}

fn new_writer() -> u64 {
    let mut b = [0u8; 8];
    // a time-derived id if the kernel has no entropy: unique enough per process
    if random_bytes(&mut b).is_err() {
        return crate::time::monotonic_ns() ^ (u64::from(std::process::id()) << 40);
    }
    u64::from_le_bytes(b) | 1
}

impl RunKey {
    /// A fresh key from getrandom(2).
    pub fn generate() -> Result<Self, MacError> {
        let mut bytes = [0u8; KEY_LEN];
        random_bytes(&mut bytes).map_err(|e| MacError::NoEntropy(e.to_string()))?;
        Ok(Self::from_bytes(bytes))
    }

    /// A key of known bytes (tests, benches).
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self { bytes }
    }

    /// The keyed MAC of one service (its derived key).
    fn service_mac(&self, service: &str) -> HmacSha256 {
        let mut d = HmacSha256::new_from_slice(&self.bytes).expect("HMAC takes any key length");
        d.update(DOMAIN);
        d.update(service.as_bytes());
        let k = d.finalize().into_bytes();
        HmacSha256::new_from_slice(&k).expect("HMAC takes any key length")
    }

    /// The sealer of a publisher on `service` (its full name), with a writer id of
    /// its own: two publishers of one process (a swap inside a test) are two writers.
    pub fn sealer(&self, service: &str) -> Sealer {
        Sealer {
            mac: self.service_mac(service),
            writer: new_writer(),
            last: Cell::new(0),
        }
    }

    /// The verifier of a subscriber on `service` (its full name).
    pub fn verifier(&self, service: &str) -> Verifier {
        Verifier {
            mac: self.service_mac(service),
            writers: [(0, 0); MAX_WRITERS],
            counts: Counts::default(),
        }
    }

    /// Arranges for `cmd`'s child to receive this key on descriptor [`CHILD_KEY_FD`]
    /// (named in [`KEY_FD_ENV`]): the key is written into a pipe now, the read end is
    /// moved to the child's descriptor 3 between fork and exec, and the parent's copy
    /// is closed when `cmd` is dropped. Nothing of the key is in argv or environ.
    pub fn hand_to(&self, cmd: &mut std::process::Command) -> Result<(), MacError> {
        use std::os::unix::process::CommandExt as _;
        let mut fds = [0i32; 2];
        // SAFETY: `fds` has room for the two descriptors pipe2 writes.
        if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
            return Err(MacError::Handoff(
                std::io::Error::last_os_error().to_string(),
            ));
        }
        // SAFETY: pipe2 just returned these two descriptors, owned by nobody else.
        let (r, w) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let mut wf = std::fs::File::from(w);
        std::io::Write::write_all(&mut wf, &self.bytes)
            .map_err(|e| MacError::Handoff(e.to_string()))?;
        drop(wf); // the child reads the key and then EOF
        cmd.env(KEY_FD_ENV, CHILD_KEY_FD.to_string());
        // SAFETY: the closure runs in the child between fork and exec and calls only
        // async-signal-safe functions (dup2, fcntl) on descriptors it owns.
        unsafe {
            cmd.pre_exec(move || {
                let fd = r.as_raw_fd();
                if fd == CHILD_KEY_FD {
                    // dup2 onto itself keeps FD_CLOEXEC: clear it instead
                    if libc::fcntl(fd, libc::F_SETFD, 0) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                } else if libc::dup2(fd, CHILD_KEY_FD) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        Ok(())
    }
}

/// `Command::new(..).with_run_key(key)` in a builder chain (tests, benches, tools that
/// start one stack process by hand); the supervisor calls [`RunKey::hand_to`].
pub trait CommandExt {
    /// Hands `key` to the child ([`RunKey::hand_to`]).
    ///
    /// # Panics
    /// If no pipe can be made (out of descriptors): for tests and benches only.
    fn with_run_key(&mut self, key: &RunKey) -> &mut Self;
}

impl CommandExt for std::process::Command {
    fn with_run_key(&mut self, key: &RunKey) -> &mut Self {
        key.hand_to(self).expect("a pipe for the run key");
        self
    }
}

/// The key of this process: installed by the supervisor (or a test), or taken from
/// the inherited descriptor on first use.
static PROCESS_KEY: OnceLock<RunKey> = OnceLock::new();

/// Installs `key` as this process's key (the supervisor, tests). A key already
/// installed stays; the installed one is returned.
pub fn install(key: RunKey) -> &'static RunKey {
    let _ = PROCESS_KEY.set(key);
    PROCESS_KEY.get().expect("set above")
}

/// Installs a fresh random key unless one is installed (the supervisor, tests).
pub fn install_generated() -> Result<&'static RunKey, MacError> {
    if let Some(k) = PROCESS_KEY.get() {
        return Ok(k);
    }
    Ok(install(RunKey::generate()?))
}

/// This process's key: the installed one, else the one handed on the inherited
/// descriptor ([`take_inherited`]).
pub fn process_key() -> Result<&'static RunKey, MacError> {
    if let Some(k) = PROCESS_KEY.get() {
        return Ok(k);
    }
    let k = take_inherited()?;
    Ok(install(k))
}

/// Reads the key from the descriptor named in [`KEY_FD_ENV`] and closes it. Makes the
/// process non-dumpable first (PR_SET_DUMPABLE 0), so a process of the same user can
/// neither read the descriptor through `/proc/<pid>/fd` nor the key from its memory.
pub fn take_inherited() -> Result<RunKey, MacError> {
    let v = std::env::var(KEY_FD_ENV).map_err(|_| MacError::NoKey)?;
    let fd: i32 = v.trim().parse().map_err(|_| MacError::BadFd(v.clone()))?;
    if fd < 0 {
        return Err(MacError::BadFd(v));
    }
    // SAFETY: prctl with PR_SET_DUMPABLE takes one integer argument.
    unsafe { libc::prctl(libc::PR_SET_DUMPABLE, 0, 0, 0, 0) };
    // SAFETY: F_GETFD only queries whether `fd` is open.
    if unsafe { libc::fcntl(fd, libc::F_GETFD) } < 0 {
        return Err(MacError::Read {
            fd,
            detail: "not an open descriptor (was the key already taken?)".into(),
        });
    }
    // SAFETY: the descriptor is open (checked) and was handed to this process for the
    // key alone; the File owns and closes it.
    let mut f = unsafe { std::fs::File::from_raw_fd(fd) };
    let mut bytes = [0u8; KEY_LEN];
    f.read_exact(&mut bytes).map_err(|e| MacError::Read {
        fd,
        detail: format!("{e} (expected {KEY_LEN} bytes)"),
    })?;
    let mut more = [0u8; 1];
    if !matches!(f.read(&mut more), Ok(0)) {
        return Err(MacError::Read {
            fd,
            detail: format!("more than {KEY_LEN} bytes"),
        });
    }
    Ok(RunKey::from_bytes(bytes))
}

/// Seals the samples of one publisher.
pub struct Sealer {
    mac: HmacSha256,
    writer: u64,
    last: Cell<u64>,
}

impl core::fmt::Debug for Sealer {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Sealer")
            .field("writer", &self.writer)
            .finish_non_exhaustive()
    }
}

fn tag_of(mac: &HmacSha256, writer: u64, stamp: u64, payload: &[u8]) -> [u8; TAG_LEN] {
    // a clone of the keyed state: two SHA-256 states, no allocation
    let mut m = mac.clone();
    m.update(&writer.to_le_bytes());
    m.update(&stamp.to_le_bytes());
    m.update(payload);
    let full = m.finalize().into_bytes();
    let mut t = [0u8; TAG_LEN];
    t.copy_from_slice(&full[..TAG_LEN]);
    t
}

impl Sealer {
    /// The header for `payload` sent at `now_ns` (stamps strictly grow).
    pub fn seal(&self, payload: &[u8], now_ns: u64) -> MsgAuth {
        let stamp = now_ns.max(self.last.get() + 1);
        self.last.set(stamp);
        MsgAuth {
            writer: self.writer,
            stamp_mono_ns: stamp,
            tag: tag_of(&self.mac, self.writer, stamp, payload),
        }
    }
}

/// What one verifier refused and accepted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub accepted: u64,
    /// Bad tag, replay, future stamp, too many writers.
    pub intrusions: u64,
    pub stale: u64,
    pub last_refusal: Option<Refusal>,
}

/// Verifies the samples of one subscriber.
pub struct Verifier {
    mac: HmacSha256,
    /// (writer, last stamp); writer 0 = free.
    writers: [(u64, u64); MAX_WRITERS],
    counts: Counts,
}

impl core::fmt::Debug for Verifier {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Verifier")
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

/// Constant-time comparison of two tags.
fn tags_equal(a: &[u8; TAG_LEN], b: &[u8; TAG_LEN]) -> bool {
    let mut d = 0u8;
    for i in 0..TAG_LEN {
        d |= a[i] ^ b[i];
    }
    d == 0
}

impl Verifier {
    /// Checks `auth` over `payload` received at `now_ns` (CLOCK_MONOTONIC). Bounded
    /// time, no allocation.
    pub fn check(&mut self, auth: &MsgAuth, payload: &[u8], now_ns: u64) -> Result<(), Refusal> {
        let r = self.check_inner(auth, payload, now_ns);
        match r {
            Ok(()) => self.counts.accepted += 1,
            Err(e) => {
                if e.is_intrusion() {
                    self.counts.intrusions += 1;
                } else {
                    self.counts.stale += 1;
                }
                self.counts.last_refusal = Some(e);
            }
        }
        r
    }

    fn check_inner(&mut self, a: &MsgAuth, payload: &[u8], now: u64) -> Result<(), Refusal> {
        if a.writer == 0
            || !tags_equal(
                &tag_of(&self.mac, a.writer, a.stamp_mono_ns, payload),
                &a.tag,
            )
        {
            return Err(Refusal::BadTag);
        }
        if a.stamp_mono_ns > now.saturating_add(FUTURE_SLACK_NS) {
            return Err(Refusal::Future {
                ahead_ns: a.stamp_mono_ns - now,
            });
        }
        let age = now.saturating_sub(a.stamp_mono_ns);
        if let Some(slot) = self.writers.iter_mut().find(|w| w.0 == a.writer) {
            if a.stamp_mono_ns <= slot.1 {
                return Err(Refusal::Replay {
                    stamp: a.stamp_mono_ns,
                    last: slot.1,
                });
            }
            if age > MAX_AGE_NS {
                return Err(Refusal::Stale { age_ns: age });
            }
            slot.1 = a.stamp_mono_ns;
            return Ok(());
        }
        if age > MAX_AGE_NS {
            return Err(Refusal::Stale { age_ns: age });
        }
        // a new writer: a free slot, or one silent for longer than a sample can be old
        // (its captures are stale by now, so forgetting it opens no replay)
        let slot = self
            .writers
            .iter_mut()
            .find(|w| w.0 == 0 || now.saturating_sub(w.1) > MAX_AGE_NS)
            .ok_or(Refusal::TooManyWriters)?;
        *slot = (a.writer, a.stamp_mono_ns);
        Ok(())
    }

    /// What this verifier accepted and refused so far.
    pub fn counts(&self) -> Counts {
        self.counts
    }
}

// ---- process-wide intrusion record (lock-free: read by every heartbeat) ----

static INTRUSIONS: AtomicU64 = AtomicU64::new(0);
static STALE: AtomicU64 = AtomicU64::new(0);
static LAST_INTRUSION_NS: AtomicU64 = AtomicU64::new(0);
/// Topic (service name after `fieldctl/<instance>/`) of the last intrusion.
static LAST_TOPIC: [AtomicU8; TOPIC_LEN] = [const { AtomicU8::new(0) }; TOPIC_LEN];
/// Bytes of [`Heartbeat::auth_topic`].
pub const TOPIC_LEN: usize = 48;

/// Records a refusal of this process (called by `ports` for every refused sample).
pub fn record(topic: &str, r: Refusal, now_ns: u64) {
    if !r.is_intrusion() {
        STALE.fetch_add(1, Ordering::Relaxed);
        return;
    }
    INTRUSIONS.fetch_add(1, Ordering::Relaxed);
    let b = topic.as_bytes();
    for (i, slot) in LAST_TOPIC.iter().enumerate() {
        slot.store(b.get(i).copied().unwrap_or(0), Ordering::Relaxed);
    }
    LAST_INTRUSION_NS.store(now_ns.max(1), Ordering::Release);
}

/// Intrusions refused by this process so far (all services).
pub fn intrusions() -> u64 {
    INTRUSIONS.load(Ordering::Relaxed)
}

/// Stale samples refused by this process so far.
pub fn stale_refusals() -> u64 {
    STALE.load(Ordering::Relaxed)
}

/// CLOCK_MONOTONIC of the last intrusion this process refused, if any.
pub fn last_intrusion_ns() -> Option<u64> {
    match LAST_INTRUSION_NS.load(Ordering::Acquire) {
        0 => None,
        t => Some(t),
    }
}

/// The topic of the last intrusion (empty if none).
pub fn last_topic() -> [u8; TOPIC_LEN] {
    let mut t = [0u8; TOPIC_LEN];
    for (o, s) in t.iter_mut().zip(LAST_TOPIC.iter()) {
        *o = s.load(Ordering::Relaxed);
    }
    t
}

/// Whether this process refused an intrusion within [`INTRUSION_HOLD_NS`] of `now_ns`.
pub fn intruded(now_ns: u64) -> bool {
    last_intrusion_ns().is_some_and(|t| now_ns.saturating_sub(t) <= INTRUSION_HOLD_NS)
}

/// Fills the authentication fields of an outgoing heartbeat (`ports::send` does this
/// for every heartbeat, so no process can forget it).
pub fn fill_heartbeat(hb: &mut Heartbeat, now_ns: u64) {
    if intruded(now_ns) {
        hb.health |= crate::msg::health::FORGED_INPUT;
    }
    hb.auth_refused = u32::try_from(intrusions()).unwrap_or(u32::MAX);
    hb.auth_stale = u32::try_from(stale_refusals()).unwrap_or(u32::MAX);
    hb.auth_topic = last_topic();
}

/// The topic of a heartbeat's last intrusion, as text.
pub fn topic_str(t: &[u8; TOPIC_LEN]) -> &str {
    let n = t.iter().position(|&b| b == 0).unwrap_or(TOPIC_LEN);
    core::str::from_utf8(&t[..n]).unwrap_or("?")
}

#[cfg(test)]
mod tests {
    use super::*;

    const SVC: &str = "fieldctl/t/drive/bus0/cmd";

    #[test]
    fn a_sealed_sample_verifies_and_every_changed_byte_is_refused() {
        let k = RunKey::from_bytes([9; KEY_LEN]);
        let s = k.sealer(SVC);
        let mut v = k.verifier(SVC);
        let payload = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let a = s.seal(&payload, 1_000);
        assert_eq!(v.check(&a, &payload, 1_000), Ok(()));
        for i in 0..payload.len() {
            let mut p = payload;
            p[i] ^= 0x01;
            let a2 = s.seal(&payload, 2_000 + i as u64);
            assert_eq!(v.check(&a2, &p, 3_000), Err(Refusal::BadTag), "byte {i}");
        }
        let mut a3 = s.seal(&payload, 5_000);
        a3.stamp_mono_ns += 1;
        assert_eq!(v.check(&a3, &payload, 6_000), Err(Refusal::BadTag));
        let mut a4 = s.seal(&payload, 7_000);
        a4.writer ^= 2;
        assert_eq!(v.check(&a4, &payload, 8_000), Err(Refusal::BadTag));
        assert_eq!(v.counts().intrusions, 10);
    }

    #[test]
    fn another_key_or_another_service_is_refused() {
        let k = RunKey::from_bytes([9; KEY_LEN]);
        let other = RunKey::from_bytes([8; KEY_LEN]);
        let p = [0u8; 16];
        let mut v = k.verifier(SVC);
        assert_eq!(
            v.check(&other.sealer(SVC).seal(&p, 10), &p, 10),
            Err(Refusal::BadTag)
        );
        let a = k.sealer("fieldctl/t/drive/bus1/cmd").seal(&p, 20);
        assert_eq!(v.check(&a, &p, 20), Err(Refusal::BadTag));
        assert_eq!(v.check(&MsgAuth::default(), &p, 30), Err(Refusal::BadTag));
    }

    #[test]
    fn a_replayed_sample_is_refused_and_a_new_one_accepted() {
        let k = RunKey::from_bytes([3; KEY_LEN]);
        let s = k.sealer(SVC);
        let mut v = k.verifier(SVC);
        let p = [7u8; 24];
        let a1 = s.seal(&p, 100);
        let a2 = s.seal(&p, 200);
        assert_eq!(v.check(&a1, &p, 150), Ok(()));
        assert_eq!(v.check(&a2, &p, 250), Ok(()));
        assert_eq!(
            v.check(&a1, &p, 300),
            Err(Refusal::Replay {
                stamp: 100,
                last: 200
            })
        );
        assert_eq!(
            v.check(&a2, &p, 300),
            Err(Refusal::Replay {
                stamp: 200,
                last: 200
            })
        );
        assert_eq!(v.check(&s.seal(&p, 400), &p, 400), Ok(()));
        // a stamp that does not grow is bumped by the sealer
        let b = s.seal(&p, 400);
        assert_eq!(b.stamp_mono_ns, 401);
        assert_eq!(v.check(&b, &p, 500), Ok(()));
    }

    #[test]
    fn stale_and_future_stamps() {
        let k = RunKey::from_bytes([4; KEY_LEN]);
        let s = k.sealer(SVC);
        let mut v = k.verifier(SVC);
        let p = [0u8; 8];
        let old = s.seal(&p, 1_000);
        let r = v.check(&old, &p, 1_000 + MAX_AGE_NS + 1);
        assert!(matches!(r, Err(Refusal::Stale { .. })));
        assert!(!r.unwrap_err().is_intrusion());
        let fut = s.seal(&p, 10 * MAX_AGE_NS);
        assert!(matches!(
            v.check(&fut, &p, 5 * MAX_AGE_NS),
            Err(Refusal::Future { .. })
        ));
        assert_eq!(v.counts().stale, 1);
        assert_eq!(v.counts().intrusions, 1);
    }

    #[test]
    fn hot_swap_writers_interleave_and_a_fifth_live_writer_is_refused() {
        let k = RunKey::from_bytes([5; KEY_LEN]);
        let mut v = k.verifier(SVC);
        let p = [0u8; 8];
        let sealers: Vec<Sealer> = (0..5).map(|_| k.sealer(SVC)).collect();
        // two writers interleaving (a hot swap): each checked against its own last
        let a = sealers[0].seal(&p, 1_000);
        let b = sealers[1].seal(&p, 900);
        assert_eq!(v.check(&a, &p, 1_100), Ok(()));
        assert_eq!(v.check(&b, &p, 1_100), Ok(()));
        assert_eq!(v.check(&sealers[2].seal(&p, 1_050), &p, 1_100), Ok(()));
        assert_eq!(v.check(&sealers[3].seal(&p, 1_060), &p, 1_100), Ok(()));
        assert_eq!(
            v.check(&sealers[4].seal(&p, 1_070), &p, 1_100),
            Err(Refusal::TooManyWriters)
        );
        // once the first is silent for longer than MAX_AGE_NS its slot is reused
        let t = 1_100 + MAX_AGE_NS + 1;
        assert_eq!(v.check(&sealers[4].seal(&p, t), &p, t), Ok(()));
    }

    #[test]
    fn the_key_goes_through_a_pipe_to_a_child() {
        // the child is `sh` reading descriptor 3 with od: the key arrives intact and
        // nothing of it is in the environment
        let k = RunKey::from_bytes(core::array::from_fn(|i| i as u8 + 0x41));
        let mut c = std::process::Command::new("sh");
        c.arg("-c").arg("od -An -tx1 <&3 | tr -d ' \\n'; echo; env");
        k.hand_to(&mut c).unwrap();
        let out = c.output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let mut lines = text.lines();
        let hex: String = k.bytes.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(lines.next().unwrap(), hex);
        assert!(text.contains(&format!("{KEY_FD_ENV}=3")));
        assert!(
            !text[hex.len()..].contains("ABCDEFGH"),
            "key bytes in the environment"
        );
    }
}
