//! What the processes tell the supervisor over iceoryx2: heartbeats (health bits,
//! forged-safety reports), data samples (staleness from the measurement epoch, drive and
//! wheel faults, sensor-to-actuator latency of the first acknowledged write) and the
//! kernel's status. Times: `now` is supervisor time (wall since start), stamps are
//! CLOCK_MONOTONIC ns converted by the loop's clock.

use std::time::{Duration, Instant};

use fieldctl_ipc::{EpochSource, FixQuality, Heartbeat, KernelMode, KernelStatus, StopReason};

use crate::config::DataTopic;
use crate::latency;
use crate::link::{self, Data};
use crate::safety::Cause;

use super::{Supervisor, epoch_source_label};

impl Supervisor {
    /// Everything the processes published since the last tick.
    pub(super) fn drain(&mut self, now: Duration) {
        let mut buf = Vec::new();
        for i in 0..self.procs.len() {
            self.drain_heartbeats(i, now);
            buf.clear();
            if let Some(d) = &self.procs[i].data {
                d.drain(&mut buf);
            }
            for d in buf.drain(..) {
                self.on_sample(i, d, now);
            }
        }
        for k in link::drain_all(&self.link.kernel_status) {
            self.on_kernel(k, now);
        }
        if let Some(l) = link::drain_all(&self.link.kernel_latency).pop() {
            self.kernel_latency = Some(l);
        }
        self.drain_recorder();
    }

    fn drain_heartbeats(&mut self, i: usize, now: Duration) {
        let pids = self.pid_of(i);
        let name = self.procs[i].spec.name.clone();
        let Some(hb) = &self.procs[i].hb else { return };
        for h in link::drain_all(hb) {
            if let Some(sw) = &mut self.swap
                && sw.idx == i
                && sw.new.as_ref().is_some_and(|r| r.pid() == h.pid)
            {
                sw.m.on_heartbeat(h.health & fieldctl_ipc::health::OK != 0, Instant::now());
            }
            if pids.contains(&h.pid) {
                self.on_heartbeat(i, &name, &h, now);
            }
        }
    }

    /// A heartbeat of one of process `i`'s own pids (also the two of a swap).
    fn on_heartbeat(&mut self, i: usize, name: &str, h: &Heartbeat, now: Duration) {
        let health = h.health;
        self.procs[i].last_hb = Some(Instant::now());
        self.procs[i].last_health = Some(health);
        self.procs[i].auth = Some((h.auth_refused, h.auth_stale, h.auth_topic));
        self.monitor.heartbeat(name, now);
        self.on_forged_input(name, h);
        let forged = (health & fieldctl_ipc::health::FORGED_SAFETY != 0)
            .then(|| format!("{name} refused safety states not signed by this supervisor"));
        let key = format!("forged/{name}");
        if forged.is_some() && self.monitor.intrusion(&key).is_none() {
            self.say(&format!(
                "INTRUSION: {}",
                forged.as_deref().unwrap_or_default()
            ));
        }
        self.monitor.set_intrusion(&key, forged);
        // A sensor bridge delivering less than its share of the device's messages: its
        // input counts as stale.
        if let Some(t @ (DataTopic::Rtk(_) | DataTopic::Imu(_))) = &self.procs[i].spec.data {
            self.monitor
                .undelivered(&t.label(), health & fieldctl_ipc::health::STALE_INPUT != 0);
            // not a stop cause (the bridge refuses those solutions itself), but no
            // sensor to arm on until a whole health window passed without it
            self.monitor.implausible(
                &t.label(),
                health & fieldctl_ipc::health::IMPLAUSIBLE_INPUT != 0,
            );
            self.monitor
                .receiver_clock_ahead(&t.label(), health & fieldctl_ipc::health::CLOCK_AHEAD != 0);
        }
        if self.procs[i].swap_failed && self.swap.is_none() {
            self.procs[i].swap_failed = false;
            self.monitor.swap_failed(None);
        }
    }

    /// A process refused samples that failed message authentication: a latched stop
    /// naming it, the service and the count (`fieldctl_ipc::mac`).
    fn on_forged_input(&mut self, name: &str, h: &Heartbeat) {
        let forged = (h.health & fieldctl_ipc::health::FORGED_INPUT != 0).then(|| {
            format!(
                "{name} refused {} sample(s) that failed authentication on {} (forged, changed or replayed)",
                h.auth_refused,
                fieldctl_ipc::mac::topic_str(&h.auth_topic)
            )
        });
        self.set_forged_input(&format!("forged-input/{name}"), forged);
    }

    /// Sets or clears one forged-input intrusion, announcing it when it starts.
    pub(super) fn set_forged_input(&mut self, key: &str, forged: Option<String>) {
        if let Some(f) = &forged
            && self.monitor.intrusion(key).is_none()
        {
            self.say(&format!("INTRUSION: {f}"));
        }
        self.monitor.set_intrusion(key, forged);
    }

    /// The supervisor's own subscriptions (heartbeats, inputs, kernel status) refused a
    /// forged or replayed sample.
    pub(super) fn own_forged_input(&mut self) {
        let now = fieldctl_ipc::time::monotonic_ns();
        let forged = fieldctl_ipc::mac::intruded(now).then(|| {
            format!(
                "supervisor refused {} sample(s) that failed authentication on {} (forged, changed or replayed)",
                fieldctl_ipc::mac::intrusions(),
                fieldctl_ipc::mac::topic_str(&fieldctl_ipc::mac::last_topic())
            )
        });
        self.set_forged_input("forged-input/supervisor", forged);
    }

    /// One data sample of process `i`: first the swap's view of it (a replacement's
    /// first sample may end the swap), then the monitor's.
    fn on_sample(&mut self, i: usize, d: Data, now: Duration) {
        let at = Instant::now();
        let seq = d.seq();
        let prev = self.procs[i].last_data;
        let actions = match &mut self.swap {
            Some(sw) if sw.idx == i => sw.m.on_sample(seq, at, prev),
            _ => Vec::new(),
        };
        self.procs[i].last_data = Some(at);
        self.procs[i].last_seq = seq;
        self.apply_swap(actions);
        self.on_data(i, d, now);
    }

    fn on_data(&mut self, i: usize, d: Data, now: Duration) {
        let label = self.procs[i]
            .spec
            .data
            .as_ref()
            .map(DataTopic::label)
            .unwrap_or_default();
        match d {
            Data::Rtk(s) => {
                // Staleness counts from the measurement epoch: the DTU's delay is part
                // of the budget, and a flushed backlog of old fixes is not fresh data.
                let Some(epoch_ns) = s.epoch_ns() else {
                    *self.inputs_err.entry(label).or_default() += 1;
                    return;
                };
                let epoch = self.clock.of_ns(epoch_ns);
                let fixed = s.fix() == Ok(FixQuality::RtkFixed);
                self.monitor.sample(&label, epoch, Some(fixed), now);
                if let Some(h) = self.hists.get_mut("rtk_age_at_supervisor") {
                    latency::record(h, now.saturating_sub(epoch));
                }
                let source =
                    EpochSource::try_from(s.epoch_source).map_or("unknown", epoch_source_label);
                self.input_epochs.insert(label.clone(), (epoch, source));
                if s.fix().is_err() {
                    *self.inputs_err.entry(label).or_default() += 1;
                }
            }
            Data::Imu(s) => {
                self.monitor
                    .sample(&label, self.clock.of_ns(s.receive_mono_ns), None, now);
            }
            Data::Drive(s) => {
                self.monitor
                    .sample(&label, self.clock.of_ns(s.publish_mono_ns), None, now);
                let running = self
                    .kernel
                    .is_some_and(|k| k.mode == KernelMode::Running.code());
                let mut worst = None::<Duration>;
                for f in s.active() {
                    let drive = format!("{label}#{}", f.drive_id);
                    self.monitor.drive_fault(&drive, f.fault_code as u32);
                    let unprotected = f.protection == fieldctl_ipc::msg::protection::FAILED;
                    self.monitor.set_pending(
                        &drive,
                        if f.online == 0 {
                            Some(format!("drive {drive} offline"))
                        } else if unprotected {
                            Some(format!(
                                "drive {drive}: its comm-loss protection could not be written \
                                 and read back, so the vfd-bridge never runs it"
                            ))
                        } else {
                            None
                        },
                    );
                    if running
                        && let Some(lat) =
                            self.first_ack((i, f.drive_id), f.ack_mono_ns, f.acked_source_mono_ns)
                    {
                        worst = Some(worst.map_or(lat, |w| w.max(lat)));
                    }
                }
                if worst.is_some() || !running {
                    self.monitor.latency(worst);
                }
            }
            Data::Steer(s) => {
                self.monitor
                    .sample(&label, self.clock.of_ns(s.publish_mono_ns), None, now);
                let running = self
                    .kernel
                    .is_some_and(|k| k.mode == KernelMode::Running.code());
                let mut worst = None::<Duration>;
                for (w, f) in s.wheels.iter().enumerate() {
                    let wheel = format!("{label}#{w}");
                    self.monitor.drive_fault(&wheel, f.fault_code as u32);
                    self.monitor.set_pending(
                        &wheel,
                        (f.online == 0).then(|| format!("wheel {wheel} offline")),
                    );
                    if running
                        && let Some(lat) =
                            self.first_ack((i, w as u8), f.ack_mono_ns, f.acked_source_mono_ns)
                    {
                        worst = Some(worst.map_or(lat, |w| w.max(lat)));
                    }
                }
                if worst.is_some() || !running {
                    self.monitor.latency(worst);
                }
            }
        }
    }

    /// Sensor-to-actuator latency of the *first* acknowledged write that carried a new
    /// sensor sample. The kernel re-publishes its last command between samples with the
    /// same source stamp; later writes of it would measure the sensor period instead.
    fn first_ack(&mut self, key: (usize, u8), ack_ns: u64, source_ns: u64) -> Option<Duration> {
        if ack_ns == 0 || source_ns == 0 || self.last_acks.get(&key) == Some(&source_ns) {
            return None;
        }
        self.last_acks.insert(key, source_ns);
        let lat = Duration::from_nanos(ack_ns.saturating_sub(source_ns));
        if let Some(h) = self.hists.get_mut("sensor_to_actuator") {
            latency::record(h, lat);
        }
        Some(lat)
    }

    fn on_kernel(&mut self, k: KernelStatus, now: Duration) {
        if self.plant_t0_ms.is_none() && k.plant_time_ms > 0 {
            self.plant_t0_ms = Some(k.plant_time_ms);
        }
        self.monitor
            .sample("kernel/status", self.clock.of_ns(k.mono_ns), None, now);
        // arming waits until the kernel sees every tower fresh with an RTK fixed solution
        let unready = k
            .active_towers()
            .iter()
            .enumerate()
            .find(|(_, t)| t.fresh == 0 || t.fix_quality != FixQuality::RtkFixed.code());
        self.monitor.set_pending(
            "kernel/towers",
            unready.map(|(i, _)| format!("kernel: tower {i} not fresh with an RTK fixed solution")),
        );
        for (t, tw) in k.active_towers().iter().enumerate().skip(1) {
            if tw.sync_error_m.is_finite() {
                self.monitor.sync_error(t as u32, tw.sync_error_m as f64);
            }
            self.monitor.sync_at_standstill(t as u32, tw.stop_sync_m());
        }
        // a Holding reported under an older epoch is the stop we already latched; the
        // kernel re-arms only when it sees the new epoch
        let holding = k.mode == KernelMode::Holding.code() && k.safety_epoch == self.epoch;
        self.monitor
            .kernel_stop(holding.then_some((u32::from(k.stop_reason), k.stop_detail)));
        // Not armed: the kernel says what would stop it at once if armed now.
        let pending = (k.pending_reason != StopReason::None.code()).then(|| {
            format!(
                "kernel: would stop at once: {}",
                fieldctl_ipc::StopText {
                    reason: k.pending_reason,
                    detail: k.pending_detail
                }
            )
        });
        self.monitor.set_pending("kernel/ready", pending);
        let x = k
            .route_done_m
            .is_finite()
            .then_some(f64::from(k.route_done_m));
        if let Some(end) = &mut self.kernel_end
            && x.is_some()
        {
            // the standing machine as the kernel measures it, for the outcome
            end.last_x_m = x;
        }
        if k.mode == KernelMode::Done.code() && !self.job_done {
            self.job_done = true;
            self.kernel_end = Some(crate::outcome::KernelEnd {
                decided_x_m: x,
                last_x_m: x,
                course_m: k
                    .route_total_m
                    .is_finite()
                    .then_some(f64::from(k.route_total_m)),
            });
            self.say(&match x {
                Some(x) => format!("kernel: job done at x = {x:.3} m (measured)"),
                None => "kernel: job done".into(),
            });
            // The job ended the machine's motion; latch that as the stop, so inputs
            // that wind down after it (a field writing its report) are not reported as
            // the cause.
            if self.latch.stop(self.clock.now(), Cause::JobDone) {
                self.epoch += 1;
                self.publish_safety(true);
            }
            if self.cfg.finish_with.is_none() {
                self.finished = true;
            }
        }
        self.kernel = Some(k);
    }
}
