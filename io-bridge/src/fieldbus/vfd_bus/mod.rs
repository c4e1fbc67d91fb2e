//! The `vfd-bridge` bus engine, sans-IO: decides which Modbus RTU transaction goes on
//! the bus next, judges the replies, and keeps the per-drive feedback.
//!
//! Time is CLOCK_MONOTONIC nanoseconds passed in (the same clock as the `*_mono_ns`
//! fields of the IPC messages). The caller writes the request bytes it is given,
//! feeds received bytes back, and publishes [`VfdBus::take_status`].
//!
//! What each drive is told (its *desired* state) is recomputed from the newest
//! `DriveCommand` and `SafetyState` on every [`VfdBus::set_inputs`]:
//! it runs only if the safety state is `Armed`, the command is younger than the
//! command timeout, was computed under the current (or a newer) safety epoch, has an
//! entry for this drive (same drive id and slave address) with `run = 1`, a valid
//! direction and a frequency within `0..=max_hz`. Anything else means stop (the
//! drive's ramp-down stop command, setpoint 0).
//!
//! Scheduling, one transaction at a time: urgent stops, then the start-up comm-loss
//! parameter of each drive that configures one (FC06, then an FC03 read-back that
//! must return the value written), pending writes (round robin), the first poll of
//! each drive not known yet, then due status polls. A drive with a comm-loss
//! parameter gets no run command until it is verified; one that refuses it or reads
//! back another value never does ([`Protection::Failed`], counted, logged at error,
//! the bridge heartbeats `DEGRADED`). A transaction that
//! fails (timeout, CRC error, malformed reply, exception) is retried up to
//! `retries` times; then the drive is skipped for one poll period so a dead drive
//! cannot starve the others. An exception is reported at once (the drive answered:
//! online, the code in `fault_code`). A drive that does not answer is reported
//! offline only at its `offline_after_failures`-th failed transaction in a row, or
//! at a failed transaction when its last good reply is older than `offline_after_ms`
//! (wall): one late reply on a loaded host is a missed transaction, counted and
//! logged, not a dead drive.
//!
//! No feedback before every drive's state is known: [`VfdBus::take_status`] and
//! [`VfdBus::all_known`] hold the first `DriveStatus` back until each drive has
//! completed a status poll, answered with an exception or been found offline. A
//! freshly started bridge (a restart, a hot swap) would otherwise publish the zero
//! value, `online = 0` for every drive, and the kernel would stop on that; held back,
//! the consumer's staleness limit on the previous status decides instead.
//!
//! Operator fault reset ([`VfdBus::on_fault_reset_seq`]): a new `fault_reset_seq` in
//! the safety state (the first value seen is the baseline, not an order) while it is
//! `SafeStopped` resets every drive whose active fault is its map's comm-loss fault:
//! one FC06 of the map's fault-reset command to the control word, then the stop again
//! (at once) and a status poll (at once), so the cleared fault is reported within a
//! few transactions. Any other fault is left alone (it needs a person at the drive).
//! Never while armed: an order seen while `Armed` is consumed and ignored, and arming
//! cancels a reset not yet written.
//!
//! The age check at the last point ([`VfdBus::next_request`]): before each attempt of
//! a run write, `now + worst write-and-ack time × steps left > source epoch + budget`
//! refuses the setpoint: the job becomes the drive's safe command (its `safe_stop`,
//! as on `SafeStopped`), stamped with the refused setpoint's epoch so its age is still
//! seen, counted (`late_setpoints`), logged (throttled) and flagged in the health for
//! [`LATE_WINDOW_NS`]. The same source is not tried again (a newer one is). The worst
//! write-and-ack time is the largest of `write_ack_worst_ms`, the RTU wire time of a
//! write at the baud rate, and the longest write attempt of the last
//! [`WRITE_SAMPLES`] (request start to reply; measured, so a slow drive or a loaded
//! host counts). A run write acknowledged later than the budget after its epoch all
//! the same is counted (`late_acks`) and logged: the check's miss, which the
//! supervisor's latency stop then judges.
//!
//! `fault_code` in the feedback is the drive's own fault register; when the drive
//! answers with a Modbus exception and has no fault of its own it is
//! [`EXCEPTION_FAULT_BASE`]` | function << 8 | exception code` (e.g. `0x9002`: FC16
//! rejected with "illegal data address").

use fieldctl_ipc::{Direction, DriveCommand, DriveFeedback, DriveStatus, SafetyState};

use super::modbus::{Link, Master, MasterStats, ModbusError, RtuTiming};
use super::vfd_config::{DriveSpec, SafeStop, WallTiming};
use crate::health::{Delivery, DropWindow, Say, Throttle};

// Which transaction goes on the bus next, and its request.
mod schedule;
// What a reply (or its absence) does to the drive's slot.
mod reply;

/// Repeated warnings of one cause and drive: the first at once, then one line per
/// period with the count of those not logged.
const WARN_PERIOD_NS: u64 = 10_000_000_000;
/// Failed or refused transactions over this window (wall) ...
const REFUSAL_WINDOW_NS: u64 = 5_000_000_000;
/// ... above this share make the bridge `DEGRADED` ...
const REFUSAL_FRACTION: f64 = 0.1;
/// ... once the window has at least this many failed ones.
const REFUSAL_MIN_FAILED: u64 = 3;
/// The window is fed at most this often (one sample per transaction would overrun
/// its buffer on a fast bus).
const REFUSAL_SAMPLE_NS: u64 = 20_000_000;

/// A refused setpoint or a late acknowledgement flags the health this long (wall).
pub const LATE_WINDOW_NS: u64 = 5_000_000_000;
/// Write attempts the measured worst write-and-ack time is the maximum of.
pub const WRITE_SAMPLES: usize = 32;

/// Marks a `fault_code` that carries a Modbus exception instead of a drive fault.
pub const EXCEPTION_FAULT_BASE: u16 = 0x8000;

/// Most contiguous read groups a drive's status needs (status, frequency, fault).
const MAX_GROUPS: usize = 3;
/// Registers at most this far apart are read in one FC03 request. 1 = only
/// adjacent ones: a drive may answer "illegal data address" for a gap register.
const MERGE_SPAN: u16 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Desired {
    run: bool,
    /// A stop that is a safe stop of a `safe_stop = "quick"` drive: the map's quick
    /// stop instead of the ramp.
    quick: bool,
    reverse: bool,
    setpoint_raw: u16,
    source_mono_ns: u64,
    cmd_seq: u64,
}

impl Desired {
    const STOP: Desired = Desired {
        run: false,
        quick: false,
        reverse: false,
        setpoint_raw: 0,
        source_mono_ns: 0,
        cmd_seq: 0,
    };
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Op {
    /// Comm-loss timeout parameter (start-up).
    CommTimeout,
    /// FC03 read-back of the comm-loss parameter just written.
    VerifyCommTimeout,
    /// FC06 of the map's fault-reset command to the control word (operator order).
    FaultReset,
    /// FC16 control word + setpoint (adjacent registers).
    WriteBoth,
    WriteSetpoint,
    WriteControl,
    /// FC03 of read group `n`.
    Read(u8),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Job {
    drive: usize,
    ops: [Option<Op>; MAX_GROUPS],
    next: usize,
    attempt: u8,
    /// What a write job carries (snapshot at job start).
    desired: Desired,
    is_write: bool,
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    spec: DriveSpec,
    groups: [(u16, u16); MAX_GROUPS],
    n_groups: usize,
    desired: Desired,
    written: Option<Desired>,
    last_write_ns: u64,
    comm_timeout_pending: bool,
    /// The comm-loss parameter's state; a drive runs only when it is `None` (nothing
    /// configured) or verified.
    protection: Protection,
    /// Value of the read-back in progress.
    read_comm: Option<u16>,
    next_poll_ns: u64,
    skip_until_ns: u64,
    /// Values of the poll in progress.
    read_status: Option<u16>,
    read_freq: Option<u16>,
    read_fault: Option<u16>,
    exception: Option<(u8, u8)>,
    fb: DriveFeedback,
    /// Shutdown: a stop was written (or tried to the end).
    stop_done: bool,
    /// The last stop write failed all attempts.
    stop_failed: bool,
    /// A poll completed, an exception came or the drive was found offline: `fb` is
    /// this drive's state, not the zero value.
    known: bool,
    /// Failed transactions since the last reply (any reply, exceptions too).
    fails_in_row: u8,
    /// When the last reply came (0: none yet; the bus start counts then).
    last_good_ns: u64,
    /// An operator's fault reset is to be written (comm-loss fault, safe-stopped).
    reset_pending: bool,
    /// Command seq of the last run refused for missing protection (counted once).
    refused_seq: u64,
    /// The current command's entry for this drive was refused (above `max_hz`, bad
    /// direction): the drive is stopped.
    scale_refused: bool,
    /// Command seq of the last refused entry (counted once per command).
    scale_seq: u64,
    /// Source epoch of the last run setpoint refused as too old (not tried again).
    late_source: u64,
    scale_log: Throttle,
    /// "drive refused request" (Modbus exceptions).
    exception_log: Throttle,
}

/// A drive's comm-loss protection (its `comm_timeout_s` parameter).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protection {
    /// None configured: the drive runs without one (the config's choice).
    NotConfigured,
    /// Not written and read back yet: the drive gets no run command.
    Pending,
    /// Written and read back equal.
    Verified,
    /// Refused by the drive or read back different: never a run command.
    Failed,
}

/// What an operator's fault-reset order did to one drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriveReset {
    pub drive_id: u8,
    pub slave: u8,
    /// The active fault code.
    pub code: u16,
    /// Reset written (its comm-loss fault); false: refused, another fault (needs a
    /// person at the drive) or the drive is offline.
    pub reset: bool,
}

/// What a safety sample's `fault_reset_seq` meant ([`VfdBus::on_fault_reset_seq`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ResetOrder {
    /// The first value this bridge saw: the baseline, not an order.
    Baseline(u32),
    /// The same value as before.
    Unchanged,
    /// A new value while `Armed`: ignored (never reset a drive while armed).
    WhileArmed(u32),
    /// A new value while `SafeStopped`: every faulted drive and what was done.
    Ordered(u32, Vec<DriveReset>),
}

/// Counters of the bus engine (the master's wire counters plus per-job outcomes).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusCounters {
    pub wire: MasterStats,
    pub retries: u64,
    pub failed_jobs: u64,
    pub writes_acked: u64,
    pub polls_done: u64,
    /// Commands dropped because their safety epoch was older than the state held.
    pub old_epoch_commands: u64,
    /// Commands dropped because their safety epoch is newer than any the supervisor
    /// issued (the verified state held): computed under a state it never published.
    pub unissued_epoch_commands: u64,
    /// Failed transactions that did not (yet) make the drive offline.
    pub missed_transactions: u64,
    /// Times a drive went from online (or unknown) to offline.
    pub offline_reports: u64,
    /// Drives whose comm-loss parameter could not be written and verified (refused,
    /// read back different): they never get a run command.
    pub protection_failures: u64,
    /// Run orders not written because the drive's protection is not verified (yet),
    /// counted per command.
    pub unprotected_runs_refused: u64,
    /// Setpoint entries refused (frequency outside `0..=max_hz`, unknown direction):
    /// the drive was stopped instead; counted per command and drive.
    pub scaling_errors: u64,
    /// Modbus exception replies (the drive refused a request).
    pub exceptions: u64,
    /// Run setpoints refused at the last point (source epoch + worst write-and-ack
    /// time over the budget): the drive's safe command was written instead.
    pub late_setpoints: u64,
    /// Run writes acknowledged later than the budget after their source epoch.
    pub late_acks: u64,
}

/// The bus engine of one `vfd-bridge`.
pub struct VfdBus {
    timing: WallTiming,
    master: Master,
    slots: Vec<Slot>,
    job: Option<Job>,
    rr_write: usize,
    rr_poll: usize,
    last_was_write: bool,
    shutting_down: bool,
    dirty: bool,
    seq: u64,
    counters: BusCounters,
    last_cmd_seq_counted: u64,
    /// True while the newest command is fresh, armed and of the right epoch.
    commanding: bool,
    /// First time the engine was asked for a request (origin of "no reply yet").
    started_ns: u64,
    /// Last `fault_reset_seq` seen (None: no safety sample yet).
    reset_seq: Option<u32>,
    /// The safety state of the last [`Self::set_inputs`] is `Armed`.
    armed: bool,
    /// Failed or refused share of transactions (health): the window over the
    /// cumulative counts, its last verdict and when it was fed.
    refusals: DropWindow,
    tx_total: u64,
    tx_failed: u64,
    refusal_state: Delivery,
    refusal_at_ns: u64,
    /// RTU wire time of a write transaction (0 on a stream link).
    wire_ns: u64,
    /// Durations of the last write attempts (request start to reply), ring.
    write_ns: [u64; WRITE_SAMPLES],
    write_at: usize,
    /// When the request on the wire was started.
    tx_started_ns: u64,
    /// Last refused setpoint or late acknowledgement (health window).
    late_at_ns: u64,
    late_log: Throttle,
    late_ack_log: Throttle,
}

fn read_groups(spec: &DriveSpec) -> ([(u16, u16); MAX_GROUPS], usize) {
    let m = &spec.map;
    let mut regs = [m.status_reg, m.output_freq_reg, m.fault_reg];
    regs.sort_unstable();
    let mut groups = [(0u16, 0u16); MAX_GROUPS];
    let mut n = 0;
    for r in regs {
        if n > 0 {
            let (start, count) = groups[n - 1];
            let end = start + count - 1;
            if r <= end {
                continue;
            }
            if r - end <= MERGE_SPAN {
                groups[n - 1].1 = r - start + 1;
                continue;
            }
        }
        groups[n] = (r, 1);
        n += 1;
    }
    (groups, n)
}

impl VfdBus {
    /// `baud`: Some for an RS-485 line (RTU silences), None for a stream (DTU).
    pub fn new(
        drives: &[DriveSpec],
        baud: Option<u32>,
        timing: WallTiming,
    ) -> Result<Self, ModbusError> {
        let link = match baud {
            Some(b) => Link::Serial(RtuTiming::for_baud(b)?),
            None => Link::Stream,
        };
        let slots = drives
            .iter()
            .map(|spec| {
                let (groups, n_groups) = read_groups(spec);
                Slot {
                    spec: *spec,
                    groups,
                    n_groups,
                    desired: Desired::STOP,
                    written: None,
                    last_write_ns: 0,
                    comm_timeout_pending: spec.comm_timeout.is_some(),
                    protection: if spec.comm_timeout.is_some() {
                        Protection::Pending
                    } else {
                        Protection::NotConfigured
                    },
                    read_comm: None,
                    next_poll_ns: 0,
                    skip_until_ns: 0,
                    read_status: None,
                    read_freq: None,
                    read_fault: None,
                    exception: None,
                    fb: DriveFeedback {
                        drive_id: spec.drive_id,
                        slave_addr: spec.slave,
                        ..Default::default()
                    },
                    stop_done: false,
                    stop_failed: false,
                    known: false,
                    fails_in_row: 0,
                    last_good_ns: 0,
                    reset_pending: false,
                    refused_seq: 0,
                    scale_refused: false,
                    scale_seq: 0,
                    late_source: 0,
                    scale_log: Throttle::new(WARN_PERIOD_NS),
                    exception_log: Throttle::new(WARN_PERIOD_NS),
                }
            })
            .collect();
        Ok(Self {
            timing,
            master: Master::new(link, timing.response_timeout_ns / 1000),
            slots,
            job: None,
            rr_write: 0,
            rr_poll: 0,
            last_was_write: false,
            shutting_down: false,
            dirty: false,
            seq: 0,
            counters: BusCounters::default(),
            last_cmd_seq_counted: 0,
            commanding: false,
            started_ns: 0,
            reset_seq: None,
            armed: false,
            refusals: DropWindow::new(REFUSAL_WINDOW_NS, REFUSAL_FRACTION, REFUSAL_MIN_FAILED),
            tx_total: 0,
            tx_failed: 0,
            refusal_state: Delivery::default(),
            refusal_at_ns: 0,
            wire_ns: baud.map_or(0, super::vfd_config::write_ack_wire_ns),
            write_ns: [0; WRITE_SAMPLES],
            write_at: 0,
            tx_started_ns: 0,
            late_at_ns: 0,
            late_log: Throttle::new(WARN_PERIOD_NS),
            late_ack_log: Throttle::new(WARN_PERIOD_NS),
        })
    }

    /// The worst write-and-acknowledge time the age check uses, wall ns: the largest
    /// of the configured one, the RTU wire time and the longest of the last
    /// [`WRITE_SAMPLES`] write attempts.
    pub fn write_ack_worst_ns(&self) -> u64 {
        let measured = self.write_ns.iter().copied().max().unwrap_or(0);
        self.timing
            .write_ack_worst_ns
            .max(self.wire_ns)
            .max(measured)
    }

    /// The budget the age check and the late-ack count use, wall ns (machine / K).
    pub fn budget_ns(&self) -> u64 {
        self.timing.budget_ns
    }

    /// A setpoint was refused, or a run write acknowledged late, within the last
    /// [`LATE_WINDOW_NS`] (health: `LATE_SETPOINT | DEGRADED`).
    pub fn late_recently(&self, now_ns: u64) -> bool {
        self.late_at_ns != 0 && now_ns.saturating_sub(self.late_at_ns) < LATE_WINDOW_NS
    }

    /// A safety sample's `fault_reset_seq`; `safe_stopped`: the sample's mode is
    /// `SafeStopped`. The first value is the baseline (a restarted bridge does not
    /// reset on it); each new value while safe-stopped orders a reset of every drive
    /// whose active fault is its map's comm-loss fault (online, state known).
    pub fn on_fault_reset_seq(&mut self, seq: u32, safe_stopped: bool) -> ResetOrder {
        let Some(last) = self.reset_seq.replace(seq) else {
            return ResetOrder::Baseline(seq);
        };
        if last == seq {
            return ResetOrder::Unchanged;
        }
        if !safe_stopped || self.shutting_down {
            return ResetOrder::WhileArmed(seq);
        }
        let mut done = Vec::new();
        for s in &mut self.slots {
            let code = s.fb.fault_code;
            if code == 0 {
                continue;
            }
            let reset = s.known && s.fb.online == 1 && s.spec.map.is_comm_loss(code);
            s.reset_pending |= reset;
            done.push(DriveReset {
                drive_id: s.spec.drive_id,
                slave: s.spec.slave,
                code,
                reset,
            });
        }
        ResetOrder::Ordered(seq, done)
    }

    /// Fault resets ordered and not yet written.
    pub fn resets_pending(&self) -> usize {
        self.slots.iter().filter(|s| s.reset_pending).count()
    }

    pub fn counters(&self) -> BusCounters {
        BusCounters {
            wire: self.master.stats,
            ..self.counters
        }
    }

    /// Whether the newest command currently drives the bus (armed, fresh, epoch ok).
    pub fn commanding(&self) -> bool {
        self.commanding
    }

    /// Recompute every drive's desired state from the newest command and safety state.
    pub fn set_inputs(&mut self, cmd: Option<&DriveCommand>, safety: &SafetyState, now_ns: u64) {
        let mut usable = None;
        if !self.shutting_down
            && safety.is_armed()
            && let Some(c) = cmd
        {
            let fresh = now_ns.saturating_sub(c.issued_mono_ns) <= self.timing.command_timeout_ns;
            // Only the epoch the (verified) safety state carries: an older one was
            // stopped since, a newer one the supervisor never issued.
            if c.safety_epoch != safety.epoch {
                if c.seq != self.last_cmd_seq_counted {
                    self.last_cmd_seq_counted = c.seq;
                    if c.safety_epoch < safety.epoch {
                        self.counters.old_epoch_commands += 1;
                    } else {
                        self.counters.unissued_epoch_commands += 1;
                    }
                }
            } else if fresh {
                usable = Some(c);
            }
        }
        self.commanding = usable.is_some();
        self.armed = safety.is_armed();
        // A safe stop: not armed (a supervisor stop, a kernel stop latched by it, a stale
        // safety state), or armed without a usable command (the kernel is silent or
        // on another epoch). A stop entry of a usable command is the kernel's own
        // ramp-down.
        let safe_stop = usable.is_none();
        for s in &mut self.slots {
            // never reset a drive while armed
            s.reset_pending &= !self.armed && !self.shutting_down;
            let quick = safe_stop && s.spec.safe_stop == SafeStop::Quick;
            let mut refused = None;
            s.desired = usable
                .and_then(|c| {
                    c.active()
                        .iter()
                        .find(|e| e.drive_id == s.spec.drive_id && e.slave_addr == s.spec.slave)
                })
                .map_or(Desired::STOP, |e| {
                    let dir = Direction::try_from(e.direction);
                    let raw = s.spec.map.encode_setpoint(e.freq_hz);
                    match (e.run, dir, raw) {
                        (1, Ok(d), Ok(raw)) => Desired {
                            run: true,
                            quick: false,
                            reverse: d == Direction::Reverse,
                            setpoint_raw: raw,
                            source_mono_ns: e.source_mono_ns,
                            cmd_seq: usable.map_or(0, |c| c.seq),
                        },
                        // A valid stop entry keeps its stamps (latency of stops too).
                        (0, _, _) => Desired {
                            source_mono_ns: e.source_mono_ns,
                            cmd_seq: usable.map_or(0, |c| c.seq),
                            ..Desired::STOP
                        },
                        (_, Err(_), _) => {
                            refused = Some((e.freq_hz, "unknown direction"));
                            Desired::STOP
                        }
                        (_, _, Err(_)) => {
                            refused = Some((e.freq_hz, "frequency outside 0..=max_hz"));
                            Desired::STOP
                        }
                        _ => Desired::STOP,
                    }
                });
            s.scale_refused = refused.is_some();
            if let (Some((hz, why)), Some(c)) = (refused, usable)
                && c.seq != s.scale_seq
            {
                s.scale_seq = c.seq;
                self.counters.scaling_errors += 1;
                if let Say::Log { suppressed } = s.scale_log.hit(now_ns) {
                    tracing::warn!(
                        drive = s.spec.drive_id,
                        slave = s.spec.slave,
                        freq_hz = hz,
                        max_hz = s.spec.map.max_hz,
                        suppressed,
                        total = s.scale_log.total(),
                        "setpoint refused ({why}): drive stopped"
                    );
                }
            }
            if quick {
                s.desired.quick = true;
            }
            // No run command before the drive's last line of defence is in place.
            if s.desired.run
                && !matches!(
                    s.protection,
                    Protection::NotConfigured | Protection::Verified
                )
            {
                if s.desired.cmd_seq != s.refused_seq {
                    s.refused_seq = s.desired.cmd_seq;
                    self.counters.unprotected_runs_refused += 1;
                }
                s.desired = Desired {
                    source_mono_ns: s.desired.source_mono_ns,
                    cmd_seq: s.desired.cmd_seq,
                    ..Desired::STOP
                };
            }
        }
    }

    /// Each drive's comm-loss protection state.
    pub fn protection(&self) -> impl Iterator<Item = (u8, u8, Protection)> + '_ {
        self.slots
            .iter()
            .map(|s| (s.spec.drive_id, s.spec.slave, s.protection))
    }

    /// Some drive's current setpoint is refused (scaling): it is stopped.
    pub fn any_scaling_refused(&self) -> bool {
        self.slots.iter().any(|s| s.scale_refused)
    }

    /// Failed or refused transactions above their share over the window (health).
    pub fn refusing(&self, now_ns: u64) -> bool {
        // a verdict older than the window (no transactions since) has expired
        self.refusal_state.degraded && now_ns.saturating_sub(self.refusal_at_ns) < REFUSAL_WINDOW_NS
    }

    /// Some drive's protection failed (it is never run): the bridge is degraded.
    pub fn any_protection_failed(&self) -> bool {
        self.slots
            .iter()
            .any(|s| s.protection == Protection::Failed)
    }

    /// Stop every drive and never run again; see [`Self::shutdown_complete`].
    pub fn begin_shutdown(&mut self) {
        self.shutting_down = true;
        self.commanding = false;
        for s in &mut self.slots {
            s.desired = Desired {
                quick: s.spec.safe_stop == SafeStop::Quick,
                ..Desired::STOP
            };
            s.written = None;
            s.stop_done = false;
            s.skip_until_ns = 0;
            s.comm_timeout_pending = false;
        }
        // A running poll may finish; a running write is re-done as a stop.
    }

    /// Every drive has acknowledged a stop since [`Self::begin_shutdown`] (or failed
    /// all attempts).
    pub fn shutdown_complete(&self) -> bool {
        self.shutting_down && self.job.is_none() && self.slots.iter().all(|s| s.stop_done)
    }

    /// Whether every drive acknowledged its current stop (no drive told to run).
    pub fn all_stopped_acked(&self) -> bool {
        self.slots
            .iter()
            .all(|s| !s.desired.run && s.written.is_some_and(|w| !w.run))
    }

    /// Every drive's state is known (see the module doc): feedback may be published.
    pub fn all_known(&self) -> bool {
        self.slots.iter().all(|s| s.known)
    }

    /// A fresh `DriveStatus` if feedback changed since the last call and every
    /// drive's state is known.
    pub fn take_status(&mut self, now_ns: u64) -> Option<DriveStatus> {
        if !self.dirty || !self.all_known() {
            return None;
        }
        self.dirty = false;
        Some(self.status(now_ns))
    }

    /// The current feedback of every drive (advances `seq`); a drive whose state is
    /// not known yet reads as the zero value (`online = 0`), so a publisher checks
    /// [`Self::all_known`] first.
    pub fn status(&mut self, now_ns: u64) -> DriveStatus {
        self.seq += 1;
        let mut st = DriveStatus {
            seq: self.seq,
            publish_mono_ns: now_ns,
            count: self.slots.len() as u8,
            ..Default::default()
        };
        st.late_setpoints = self.counters.late_setpoints as u32;
        st.late_acks = self.counters.late_acks as u32;
        for (dst, s) in st.drives.iter_mut().zip(&self.slots) {
            *dst = s.fb;
            dst.protection = match s.protection {
                Protection::NotConfigured => fieldctl_ipc::msg::protection::NOT_CONFIGURED,
                Protection::Pending => fieldctl_ipc::msg::protection::PENDING,
                Protection::Verified => fieldctl_ipc::msg::protection::VERIFIED,
                Protection::Failed => fieldctl_ipc::msg::protection::FAILED,
            };
        }
        st
    }

    /// Any drive found offline (not counting drives not polled yet).
    pub fn any_offline(&self) -> bool {
        self.slots.iter().any(|s| s.known && s.fb.online == 0)
    }

    /// Any drive reports a fault or an exception.
    pub fn any_fault(&self) -> bool {
        self.slots.iter().any(|s| s.fb.fault_code != 0)
    }
}

#[cfg(test)]
mod tests;
