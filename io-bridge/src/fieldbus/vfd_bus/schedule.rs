//! Scheduling, one transaction at a time: urgent stops, the start-up comm-loss
//! parameter (write, then read-back), pending writes (round robin), first polls,
//! then due status polls; and the Modbus request each job step puts on the wire.

use crate::fieldbus::modbus::{MAX_FRAME, Request};
use crate::fieldbus::vfd_config::SafeStop;
use crate::health::Say;

use super::{Desired, Job, MAX_GROUPS, Op, Slot, VfdBus};

impl VfdBus {
    /// When [`Self::poll`] / [`Self::next_request`] next want to run, ns: the reply
    /// deadline of the outstanding request, the end of the bus silence, or, with
    /// nothing outstanding, `u64::MAX` (the caller caps its wait).
    pub fn next_wakeup_ns(&self, now_ns: u64) -> u64 {
        if let Some(d) = self.master.deadline() {
            return d.saturating_mul(1000).max(now_ns);
        }
        let ready = self.master.ready_at().saturating_mul(1000);
        if ready > now_ns || self.job.is_some() {
            return ready.max(now_ns);
        }
        u64::MAX
    }

    /// A stop after a run: goes out before anything else, and a first failure does
    /// not hold it back (a second one does, for a poll period, so a dead drive cannot
    /// take the whole bus).
    fn urgent_stop(s: &Slot, now_ns: u64) -> bool {
        !s.desired.run
            // after a run, or a ramp-down the safe stop turns into a quick stop
            && s.written.is_some_and(|w| w.run || (s.desired.quick && !w.quick))
            && (!s.stop_failed || now_ns >= s.skip_until_ns)
    }

    fn pending_write(&self, s: &Slot, now_ns: u64) -> bool {
        if Self::urgent_stop(s, now_ns) {
            return true;
        }
        if now_ns < s.skip_until_ns {
            return false;
        }
        let since = now_ns.saturating_sub(s.last_write_ns);
        match s.written {
            None => true,
            Some(w) if w == s.desired => since >= self.timing.refresh_period_ns,
            // Refused as too old and its safe command written: only a newer sample
            // is tried again.
            Some(_) if s.desired.run && s.desired.source_mono_ns <= s.late_source => {
                since >= self.timing.refresh_period_ns
            }
            // Computed from a newer sensor sample: out at once (that is the latency the
            // kernel and the supervisor measure).
            Some(w) if s.desired.source_mono_ns > w.source_mono_ns => true,
            // New values or new stamps: at most once per write period, so a kernel
            // running at 100 Hz cannot starve the status polls.
            Some(_) => since >= self.timing.write_period_ns,
        }
    }

    fn write_job(&self, i: usize) -> Job {
        self.write_job_of(i, self.slots[i].desired)
    }

    fn write_job_of(&self, i: usize, d: Desired) -> Job {
        let s = &self.slots[i];
        let ops = if s.spec.map.control_and_setpoint_adjacent() {
            [Some(Op::WriteBoth), None, None]
        } else if d.run {
            [Some(Op::WriteSetpoint), Some(Op::WriteControl), None]
        } else {
            // Stop first; the zero setpoint can follow.
            [Some(Op::WriteControl), Some(Op::WriteSetpoint), None]
        };
        Job {
            drive: i,
            ops,
            next: 0,
            attempt: 0,
            desired: d,
            is_write: true,
        }
    }

    fn poll_job(&self, i: usize) -> Job {
        let s = &self.slots[i];
        let mut ops = [None; MAX_GROUPS];
        for (g, op) in ops.iter_mut().enumerate().take(s.n_groups) {
            *op = Some(Op::Read(g as u8));
        }
        Job {
            drive: i,
            ops,
            next: 0,
            attempt: 0,
            desired: s.desired,
            is_write: false,
        }
    }

    /// Round robin from `start` over the slots matching `want`.
    fn find(&self, start: usize, want: impl Fn(&Slot) -> bool) -> Option<usize> {
        let n = self.slots.len();
        (0..n)
            .map(|k| (start + k) % n)
            .find(|&i| want(&self.slots[i]))
    }

    /// Order: urgent stops; start-up comm-loss parameters (write + read-back);
    /// setpoint writes and polls a full period late (taking turns); first polls of
    /// drives not known yet; due polls.
    fn pick_job(&mut self, now_ns: u64) -> Option<Job> {
        let n = self.slots.len();
        if let Some(i) = self.find(self.rr_write, |s| Self::urgent_stop(s, now_ns)) {
            self.rr_write = (i + 1) % n;
            return Some(self.write_job(i));
        }
        if self.shutting_down {
            let i = self.find(self.rr_write, |s| {
                !s.stop_done && self.pending_write(s, now_ns)
            })?;
            self.rr_write = (i + 1) % n;
            return Some(self.write_job(i));
        }
        let period = self.timing.poll_period_ns;
        let poll_ok = |s: &Slot| now_ns >= s.skip_until_ns;
        // The comm-loss protection first (after urgent stops): a drive gets no run
        // command before it is written and read back, so nothing may starve it.
        if let Some(i) = self.find(0, |s| s.comm_timeout_pending && poll_ok(s)) {
            let s = &self.slots[i];
            return Some(Job {
                drive: i,
                ops: [Some(Op::CommTimeout), Some(Op::VerifyCommTimeout), None],
                next: 0,
                attempt: 0,
                desired: s.desired,
                is_write: false,
            });
        }
        // An operator's fault reset (safe-stopped only: the drives are stopped, nothing
        // else is urgent).
        if !self.armed
            && let Some(i) = self.find(0, |s| s.reset_pending && poll_ok(s))
        {
            return Some(Job {
                drive: i,
                ops: [Some(Op::FaultReset), None, None],
                next: 0,
                attempt: 0,
                desired: self.slots[i].desired,
                is_write: false,
            });
        }
        let overdue = self.find(self.rr_poll, |s| {
            poll_ok(s) && s.next_poll_ns > 0 && now_ns >= s.next_poll_ns.saturating_add(period)
        });
        let write = self.find(self.rr_write, |s| self.pending_write(s, now_ns));
        // On a saturated bus writes and late polls take turns.
        let poll_first = self.last_was_write;
        match (overdue, write) {
            (Some(i), _) if poll_first || write.is_none() => {
                self.rr_poll = (i + 1) % n;
                self.last_was_write = false;
                return Some(self.poll_job(i));
            }
            (_, Some(i)) => {
                self.rr_write = (i + 1) % n;
                self.last_was_write = true;
                return Some(self.write_job(i));
            }
            _ => {}
        }
        self.last_was_write = false;
        // Feedback is held back until every drive was polled once (a restart or a hot
        // swap is a gap in the status): those first polls go before the parameters.
        if let Some(i) = self.find(self.rr_poll, |s| {
            !s.known && poll_ok(s) && now_ns >= s.next_poll_ns
        }) {
            self.rr_poll = (i + 1) % n;
            return Some(self.poll_job(i));
        }
        if let Some(i) = self.find(self.rr_poll, |s| poll_ok(s) && now_ns >= s.next_poll_ns) {
            self.rr_poll = (i + 1) % n;
            return Some(self.poll_job(i));
        }
        None
    }

    fn request_for(&self, job: &Job) -> Request {
        let s = &self.slots[job.drive];
        let m = &s.spec.map;
        let d = job.desired;
        let control = if d.run && d.reverse {
            m.cmd_run_reverse
        } else if d.run {
            m.cmd_run_forward
        } else if d.quick {
            m.cmd_quick_stop.unwrap_or(m.cmd_stop)
        } else {
            m.cmd_stop
        };
        let slave = s.spec.slave;
        match job.ops[job.next].unwrap_or(Op::Read(0)) {
            Op::CommTimeout => {
                let (addr, value) = s.spec.comm_timeout.unwrap_or((0, 0));
                Request::WriteSingle { slave, addr, value }
            }
            Op::VerifyCommTimeout => Request::ReadHolding {
                slave,
                start: s.spec.comm_timeout.map_or(0, |(a, _)| a),
                count: 1,
            },
            Op::FaultReset => Request::WriteSingle {
                slave,
                addr: m.control_reg,
                value: m.cmd_fault_reset,
            },
            Op::WriteBoth => {
                let mut values = [0u16; crate::fieldbus::modbus::MAX_WRITE];
                values[0] = control;
                values[1] = d.setpoint_raw;
                Request::WriteMultiple {
                    slave,
                    start: m.control_reg,
                    count: 2,
                    values,
                }
            }
            Op::WriteSetpoint => Request::WriteSingle {
                slave,
                addr: m.setpoint_reg,
                value: d.setpoint_raw,
            },
            Op::WriteControl => Request::WriteSingle {
                slave,
                addr: m.control_reg,
                value: control,
            },
            Op::Read(g) => {
                let (start, count) = s.groups[usize::from(g)];
                Request::ReadHolding {
                    slave,
                    start,
                    count,
                }
            }
        }
    }

    /// The age check: would this run write, started now, be acknowledged later than
    /// the budget after its source epoch, at the worst write-and-ack time for each of
    /// its steps left? (A setpoint without an epoch cannot be judged: refused too.)
    fn too_late(&self, job: &Job, now_ns: u64) -> bool {
        let steps = job.ops[job.next..].iter().flatten().count().max(1) as u64;
        let ack_by = now_ns.saturating_add(self.write_ack_worst_ns().saturating_mul(steps));
        let src = job.desired.source_mono_ns;
        src == 0 || ack_by > src.saturating_add(self.timing.budget_ns)
    }

    /// Turns a run write that fails the age check into the drive's safe command (the
    /// `SafeStopped` one), stamped with the refused setpoint's epoch and seq.
    fn refuse_late(&mut self, job: Job, now_ns: u64) -> Job {
        let d = job.desired;
        let worst_ns = self.write_ack_worst_ns();
        let i = job.drive;
        let quick = self.slots[i].spec.safe_stop == SafeStop::Quick;
        let safe = Desired {
            quick,
            source_mono_ns: d.source_mono_ns,
            cmd_seq: d.cmd_seq,
            ..Desired::STOP
        };
        self.counters.late_setpoints += 1;
        self.late_at_ns = now_ns.max(1);
        let s = &mut self.slots[i];
        s.late_source = s.late_source.max(d.source_mono_ns);
        if let Say::Log { suppressed } = self.late_log.hit(now_ns) {
            tracing::warn!(
                drive = s.spec.drive_id,
                slave = s.spec.slave,
                age_ms = now_ns.saturating_sub(d.source_mono_ns) as f64 / 1e6,
                write_ack_worst_ms = worst_ns as f64 / 1e6,
                budget_ms = self.timing.budget_ns as f64 / 1e6,
                suppressed,
                total = self.counters.late_setpoints,
                "setpoint too old for the budget: safe command written instead"
            );
        }
        self.write_job_of(i, safe)
    }

    /// The next request to put on the wire, if the bus is free and something is due.
    /// Returns the frame length written into `out`.
    pub fn next_request(&mut self, now_ns: u64, out: &mut [u8; MAX_FRAME]) -> Option<usize> {
        if self.started_ns == 0 {
            self.started_ns = now_ns.max(1);
        }
        let now_us = now_ns / 1000;
        if !self.master.is_idle() || now_us < self.master.ready_at() {
            return None;
        }
        if self.job.is_none() {
            self.job = self.pick_job(now_ns);
        }
        let mut job = self.job?;
        if job.is_write && job.desired.run && self.too_late(&job, now_ns) {
            job = self.refuse_late(job, now_ns);
            self.job = Some(job);
        }
        let req = self.request_for(&job);
        match self.master.start(&req, now_us, out) {
            Ok(n) => {
                self.tx_started_ns = now_ns;
                Some(n)
            }
            Err(e) => {
                // Only reachable with a map that encodes an illegal request.
                tracing::error!(slave = req.slave(), error = %e, "cannot encode request");
                self.fail_job(e, now_ns);
                None
            }
        }
    }
}
