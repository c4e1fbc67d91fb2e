//! Completion: what a reply, an exception or a timeout does to the outstanding job
//! and to its drive's slot (feedback, protection, offline judgement, acknowledges).

use crate::fieldbus::drives::RunState;
use crate::fieldbus::modbus::{FC_WRITE_MULTIPLE, FC_WRITE_SINGLE, ModbusError, Response};
use crate::health::Say;
use fieldctl_ipc::Direction;

use super::{
    EXCEPTION_FAULT_BASE, Job, MAX_GROUPS, Op, Protection, REFUSAL_SAMPLE_NS, Slot, VfdBus,
    WRITE_SAMPLES,
};

impl VfdBus {
    /// Bytes received from the bus.
    pub fn on_bytes(&mut self, bytes: &[u8], now_ns: u64) {
        if let Some(r) = self.master.feed(bytes, now_ns / 1000) {
            self.complete(r, now_ns);
        }
    }

    /// Check the response timeout; call when no bytes arrived.
    pub fn poll(&mut self, now_ns: u64) {
        if let Some(r) = self.master.poll(now_ns / 1000) {
            self.complete(r, now_ns);
        }
    }

    /// The link went down (TCP peer lost, write failed): the outstanding
    /// transaction failed.
    pub fn link_lost(&mut self, now_ns: u64) {
        if !self.master.is_idle() {
            self.master.abort();
            self.fail_job(ModbusError::Timeout, now_ns);
        }
    }

    fn complete(&mut self, r: Result<Response, ModbusError>, now_ns: u64) {
        let Some(mut job) = self.job else { return };
        self.tx_total += 1;
        self.tx_failed += u64::from(r.is_err());
        if self.refusal_at_ns == 0 || now_ns.saturating_sub(self.refusal_at_ns) >= REFUSAL_SAMPLE_NS
        {
            self.refusal_state = self.refusals.observe(now_ns, self.tx_total, self.tx_failed);
            self.refusal_at_ns = now_ns.max(1);
        }
        if matches!(r, Err(ModbusError::Exception { .. })) {
            self.counters.exceptions += 1;
        }
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                if job.attempt < self.timing.retries {
                    job.attempt += 1;
                    self.counters.retries += 1;
                    tracing::debug!(
                        slave = self.slots[job.drive].spec.slave,
                        attempt = job.attempt + 1,
                        error = %e,
                        "retrying request"
                    );
                    self.job = Some(job);
                    return;
                }
                self.fail_job(e, now_ns);
                return;
            }
        };
        let op = job.ops[job.next];
        if job.is_write {
            // what a write attempt takes on this bus (the age check's worst case)
            self.write_ns[self.write_at] = now_ns.saturating_sub(self.tx_started_ns);
            self.write_at = (self.write_at + 1) % WRITE_SAMPLES;
        }
        let s = &mut self.slots[job.drive];
        Self::answered(s, now_ns);
        Self::store_reply(s, op, &r);
        job.next += 1;
        job.attempt = 0;
        if job.next < MAX_GROUPS && job.ops[job.next].is_some() {
            self.job = Some(job);
            return;
        }
        // Job done.
        self.job = None;
        self.finish_job(op, &job, now_ns);
    }

    /// Keeps what a good reply to step `op` carried (a read-back, status registers)
    /// in the slot until its job is done.
    fn store_reply(s: &mut Slot, op: Option<Op>, r: &Response) {
        if op == Some(Op::VerifyCommTimeout) {
            s.read_comm = r.registers().first().copied();
        }
        if let Some(Op::Read(g)) = op {
            let (start, _) = s.groups[usize::from(g)];
            let m = s.spec.map;
            for (k, &v) in r.registers().iter().enumerate() {
                let addr = start + k as u16;
                if addr == m.status_reg {
                    s.read_status = Some(v);
                }
                if addr == m.output_freq_reg {
                    s.read_freq = Some(v);
                }
                if addr == m.fault_reg {
                    s.read_fault = Some(v);
                }
            }
        }
    }

    /// Every step of `job` was answered, the last one being `op`: what the job was for
    /// takes effect (protection verified, reset written, feedback, acknowledge).
    fn finish_job(&mut self, op: Option<Op>, job: &Job, now_ns: u64) {
        let s = &mut self.slots[job.drive];
        match op {
            Some(Op::VerifyCommTimeout) => {
                s.comm_timeout_pending = false;
                let (addr, want) = s.spec.comm_timeout.unwrap_or((0, 0));
                match s.read_comm.take() {
                    Some(v) if v == want => {
                        s.protection = Protection::Verified;
                        tracing::info!(
                            slave = s.spec.slave,
                            register = format_args!("{addr:#06x}"),
                            value = want,
                            "comm-loss timeout written and read back"
                        );
                    }
                    got => {
                        s.protection = Protection::Failed;
                        self.counters.protection_failures += 1;
                        tracing::error!(
                            drive = s.spec.drive_id,
                            slave = s.spec.slave,
                            register = format_args!("{addr:#06x}"),
                            wrote = want,
                            read_back = ?got,
                            "comm-loss timeout read back different: this drive gets no run command"
                        );
                    }
                }
            }
            Some(Op::FaultReset) => {
                s.reset_pending = false;
                // The reset command is an edge: the stop goes out again at once, and a
                // poll reports what the drive says now.
                s.written = None;
                s.next_poll_ns = now_ns;
                tracing::info!(
                    drive = s.spec.drive_id,
                    slave = s.spec.slave,
                    code = format_args!("{:#06x}", s.fb.fault_code),
                    "fault reset written (comm-loss fault, operator order)"
                );
            }
            Some(Op::Read(_)) => {
                Self::status_read(s, now_ns);
                s.next_poll_ns = now_ns + self.timing.poll_period_ns;
                self.counters.polls_done += 1;
                self.dirty = true;
            }
            _ if job.is_write => {
                Self::write_acked(s, job, now_ns, self.shutting_down);
                self.counters.writes_acked += 1;
                self.dirty = true;
                let src = job.desired.source_mono_ns;
                let budget = self.timing.budget_ns;
                if job.desired.run && now_ns.saturating_sub(src) > budget {
                    // the age check's miss (a write slower than its worst case)
                    self.counters.late_acks += 1;
                    self.late_at_ns = now_ns.max(1);
                    if let Say::Log { suppressed } = self.late_ack_log.hit(now_ns) {
                        tracing::error!(
                            drive = s.spec.drive_id,
                            slave = s.spec.slave,
                            age_ms = now_ns.saturating_sub(src) as f64 / 1e6,
                            budget_ms = budget as f64 / 1e6,
                            suppressed,
                            total = self.counters.late_acks,
                            "run write acknowledged later than the budget after its epoch"
                        );
                    }
                }
            }
            _ => {}
        }
    }

    /// A status poll's groups all answered: the feedback from the registers read.
    fn status_read(s: &mut Slot, now_ns: u64) {
        let m = s.spec.map;
        if let (Some(st), Some(f), Some(fault)) = (s.read_status, s.read_freq, s.read_fault) {
            s.fb.status_word = st;
            s.fb.actual_freq_hz = m.decode_output_hz(f);
            s.fb.direction = match m.decode_status(st) {
                RunState::RunningReverse => Direction::Reverse as u8,
                _ => Direction::Forward as u8,
            };
            if s.exception.map(|(fc, _)| fc) == Some(0x03) {
                s.exception = None;
            }
            s.fb.fault_code = if fault != 0 {
                fault
            } else {
                s.exception.map_or(0, |(fc, code)| {
                    EXCEPTION_FAULT_BASE | u16::from(fc) << 8 | u16::from(code)
                })
            };
            s.fb.read_mono_ns = now_ns;
            s.known = true;
        }
        s.read_status = None;
        s.read_freq = None;
        s.read_fault = None;
    }

    /// A write job acknowledged: what the drive was written, and its acknowledge.
    fn write_acked(s: &mut Slot, job: &Job, now_ns: u64, shutting_down: bool) {
        s.written = Some(job.desired);
        s.last_write_ns = now_ns;
        s.stop_failed = false;
        if matches!(s.exception, Some((fc, _)) if fc == FC_WRITE_SINGLE || fc == FC_WRITE_MULTIPLE)
        {
            s.exception = None;
            if s.fb.fault_code & EXCEPTION_FAULT_BASE != 0 {
                s.fb.fault_code = 0;
            }
        }
        // The first write carrying a sample's setpoint is its acknowledge; later
        // writes computed from the same sample do not make it look older.
        if job.desired.source_mono_ns != s.fb.acked_source_mono_ns
            || job.desired.source_mono_ns == 0
            // the safe command written in place of a too-old setpoint of this source
            || u8::from(job.desired.run) != s.fb.acked_run
        {
            s.fb.acked_run = u8::from(job.desired.run);
            s.fb.ack_mono_ns = now_ns;
            s.fb.acked_source_mono_ns = job.desired.source_mono_ns;
            s.fb.acked_cmd_seq = job.desired.cmd_seq;
        }
        if shutting_down && !job.desired.run {
            s.stop_done = true;
        }
    }

    pub(super) fn fail_job(&mut self, e: ModbusError, now_ns: u64) {
        let Some(job) = self.job.take() else { return };
        self.counters.failed_jobs += 1;
        let s = &mut self.slots[job.drive];
        s.read_status = None;
        s.read_freq = None;
        s.read_fault = None;
        s.skip_until_ns = now_ns + self.timing.poll_period_ns;
        match e {
            ModbusError::Exception { function, code, .. } => {
                // It answered: online, but say what it refused.
                Self::answered(s, now_ns);
                s.known = true;
                s.exception = Some((function, code.0));
                if s.fb.fault_code == 0 || s.fb.fault_code & EXCEPTION_FAULT_BASE != 0 {
                    s.fb.fault_code =
                        EXCEPTION_FAULT_BASE | u16::from(function) << 8 | u16::from(code.0);
                }
                if job.ops[0] == Some(Op::CommTimeout) {
                    // The drive refuses the parameter; do not insist, and never run it.
                    s.comm_timeout_pending = false;
                    s.read_comm = None;
                    if s.protection != Protection::Failed {
                        s.protection = Protection::Failed;
                        self.counters.protection_failures += 1;
                        tracing::error!(
                            drive = s.spec.drive_id,
                            slave = s.spec.slave,
                            error = %e,
                            "drive refused its comm-loss timeout: this drive gets no run command"
                        );
                    }
                }
                if job.ops[0] == Some(Op::FaultReset) {
                    s.reset_pending = false;
                    tracing::warn!(slave = s.spec.slave, error = %e, "drive refused the fault reset");
                }
                if let Say::Log { suppressed } = s.exception_log.hit(now_ns) {
                    tracing::warn!(
                        slave = s.spec.slave,
                        error = %e,
                        suppressed,
                        total = s.exception_log.total(),
                        "drive refused request"
                    );
                }
            }
            _ => {
                if job.ops[0] == Some(Op::FaultReset) {
                    // not insisted on: the operator orders it again
                    s.reset_pending = false;
                    tracing::warn!(slave = s.spec.slave, error = %e, "fault reset not written");
                }
                s.fails_in_row = s.fails_in_row.saturating_add(1);
                let since = s.last_good_ns.max(self.started_ns);
                let silent_ns = now_ns.saturating_sub(since);
                let attempts = u32::from(self.timing.retries) + 1;
                if s.fails_in_row >= self.timing.offline_after_failures
                    || silent_ns > self.timing.offline_after_ns
                {
                    if s.fb.online != 0 || !s.known {
                        self.counters.offline_reports += 1;
                        tracing::warn!(
                            slave = s.spec.slave,
                            error = %e,
                            failed_in_row = s.fails_in_row,
                            silent_ms = silent_ns / 1_000_000,
                            "drive offline"
                        );
                    }
                    s.fb.online = 0;
                    s.known = true;
                } else {
                    self.counters.missed_transactions += 1;
                    tracing::warn!(
                        slave = s.spec.slave,
                        error = %e,
                        attempts,
                        failed_in_row = s.fails_in_row,
                        offline_after = self.timing.offline_after_failures,
                        silent_ms = silent_ns / 1_000_000,
                        "missed transaction; drive still reported online"
                    );
                }
            }
        }
        if job.is_write && !job.desired.run {
            s.stop_failed = true;
            if self.shutting_down {
                s.stop_done = true;
            }
        }
        self.dirty = true;
    }

    /// A reply came from the drive of `s` (a good one or an exception).
    fn answered(s: &mut Slot, now_ns: u64) {
        if s.fails_in_row > 0 {
            tracing::info!(
                slave = s.spec.slave,
                failed_in_row = s.fails_in_row,
                was_offline = s.fb.online == 0,
                "drive answering again"
            );
        }
        s.fails_in_row = 0;
        s.last_good_ns = now_ns;
        s.fb.online = 1;
    }
}
