//! The stack's processes: spawning them (in file order, each after its `wait_path`),
//! reaping exits, restarting with backoff, killing hung ones, and watching iceoryx2 for
//! dead nodes and a second `safety` publisher.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use fieldctl_ipc::{Heartbeat, Subscriber};

use crate::config::{ProcessKind, ProcessSpec, Vars, expand};
use crate::link::DataSub;
use crate::process::{self, Backoff, Running};

use super::{RunError, Supervisor, TICK, stop_requested};

/// One process of the stack, as the supervisor keeps it.
pub(super) struct Proc {
    pub(super) spec: ProcessSpec,
    pub(super) exec: PathBuf,
    pub(super) args: Vec<String>,
    pub(super) run: Option<Running>,
    pub(super) backoff: Backoff,
    pub(super) restart_at: Option<Instant>,
    pub(super) gave_up: bool,
    pub(super) hb: Option<Subscriber<Heartbeat>>,
    pub(super) data: Option<DataSub>,
    pub(super) last_hb: Option<Instant>,
    /// Health bits of the newest heartbeat (`fieldctl status` names them).
    pub(super) last_health: Option<u32>,
    /// Message authentication of the newest heartbeat: intrusions and stale samples
    /// the process refused, and the topic of its last intrusion.
    pub(super) auth: Option<(u32, u32, [u8; fieldctl_ipc::mac::TOPIC_LEN])>,
    pub(super) last_data: Option<Instant>,
    /// `seq` of the newest data sample (tells a replacement's samples from the old
    /// publisher's: every publisher counts from 1).
    pub(super) last_seq: u64,
    pub(super) exits: u32,
    /// Set after a failed swap: cleared by the first heartbeat of a healthy process.
    pub(super) swap_failed: bool,
    /// The supervisor signalled the running process (killed it hung, stopped it for a
    /// lost field): a death by signal is then its own doing, not a crash.
    pub(super) signalled: bool,
}

impl Supervisor {
    pub(super) fn vars_path(&self, s: &str, name: &str) -> PathBuf {
        PathBuf::from(expand(
            s,
            &Vars {
                instance: &self.cfg.instance,
                config_dir: &self.cfg.config_dir,
                run_dir: &self.run_dir,
                time_scale: self.cfg.time_scale,
                name,
                course_m: self.cfg.course_m,
            },
        ))
    }

    pub(super) fn log_path(&self, i: usize) -> PathBuf {
        self.run_dir
            .join(format!("{}.log", self.procs[i].spec.name))
    }

    /// The process's arguments with every `{endpoint:...}` read from its ready file
    /// now (a restarted field may listen on other ports than the last one).
    fn spawn_args(&self, i: usize, exec: &Path) -> Result<Vec<String>, RunError> {
        let p = &self.procs[i];
        if !p.args.iter().any(|a| crate::config::uses_endpoint(a)) {
            return Ok(p.args.clone());
        }
        let err = |reason: String| {
            RunError::Spawn(process::SpawnError::Spawn {
                name: p.spec.name.clone(),
                exec: exec.display().to_string(),
                reason,
            })
        };
        // validation: {endpoint:...} needs a wait_path
        let w = p.spec.wait_path.as_deref().unwrap_or_default();
        let path = self.vars_path(w, &p.spec.name);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            err(format!(
                "reading its endpoints from {}: {e}",
                path.display()
            ))
        })?;
        crate::config::resolve_endpoints(&p.args, &text, &path).map_err(|e| err(e.to_string()))
    }

    pub(super) fn spawn_idx(&mut self, i: usize, exec: &Path) -> Result<Running, RunError> {
        let args = self.spawn_args(i, exec)?;
        let log = self.log_path(i);
        let env = vec![
            ("FIELDCTL_INSTANCE".to_string(), self.cfg.instance.clone()),
            (
                "FIELDCTL_TIME_SCALE".to_string(),
                self.cfg.time_scale.to_string(),
            ),
            (
                "FIELDCTL_RUN_DIR".to_string(),
                self.run_dir.display().to_string(),
            ),
            (
                fieldctl_ipc::auth::PUBLIC_KEY_ENV.to_string(),
                self.link.safety_public_key(),
            ),
        ];
        Ok(process::spawn(
            &self.procs[i].spec.name,
            exec,
            &args,
            &self.run_dir,
            &log,
            &env,
        )?)
    }

    /// Starts every process in file order, waiting for each `wait_path` first. A child
    /// that exits meanwhile ends the start-up at once with [`RunError::StartupExit`]
    /// (its name, exit status and the tail of its log), whatever it waited for.
    pub fn start_all(&mut self) -> Result<(), RunError> {
        self.starting = true;
        let r = self.start_each();
        self.starting = false;
        r
    }

    /// The start-up's failure, if a child exited (reaped by a tick).
    fn startup_failed(&mut self) -> Result<(), RunError> {
        self.startup_exit.take().map_or(Ok(()), Err)
    }

    fn start_each(&mut self) -> Result<(), RunError> {
        fieldctl_app::signals::install()?;
        for i in 0..self.procs.len() {
            if let Some(w) = self.procs[i].spec.wait_path.clone() {
                let path = self.vars_path(&w, &self.procs[i].spec.name.clone());
                let t0 = Instant::now();
                while !path.exists() {
                    self.startup_failed()?;
                    if t0.elapsed() > Duration::from_secs(30) || stop_requested() {
                        return Err(RunError::WaitPath {
                            name: self.procs[i].spec.name.clone(),
                            path: path.display().to_string(),
                            waited_s: t0.elapsed().as_secs_f64(),
                        });
                    }
                    // keep the previously started processes judged and the safety state
                    // published while we wait
                    self.tick();
                    std::thread::sleep(TICK);
                }
            }
            self.startup_failed()?;
            let exec = self.procs[i].exec.clone();
            let r = self.spawn_idx(i, &exec)?;
            let now = self.clock.now();
            let p = &mut self.procs[i];
            // the recorder is not a safety input: its death is reported, never a stop
            if p.spec.kind != ProcessKind::Recorder {
                self.monitor
                    .watch_process(&p.spec.name, now, p.hb.is_some());
            }
            if let Some(t) = &p.spec.data {
                let limit = p.spec.stale.as_secs_f64() / self.cfg.time_scale;
                self.monitor
                    .expect_input(&t.label(), now, Some(Duration::from_secs_f64(limit)));
                self.monitor.input_of(&t.label(), &p.spec.name);
            }
            let msg = format!("started {} (pid {})", p.spec.name, r.pid());
            p.run = Some(r);
            self.say(&msg);
        }
        if self
            .procs
            .iter()
            .any(|p| p.spec.kind == ProcessKind::Kernel)
        {
            self.monitor
                .expect_input("kernel/status", self.clock.now(), None);
        }
        // one last look: the last process may have failed at once
        self.reap(self.clock.now());
        self.startup_failed()
    }

    /// The last lines of a child's log, for an error message (empty if there are none).
    fn log_tail(&self, i: usize) -> String {
        use std::io::{Read as _, Seek as _, SeekFrom};
        let path = self.log_path(i);
        let Ok(mut f) = std::fs::File::open(&path) else {
            return String::new();
        };
        let len = f.metadata().map_or(0, |m| m.len());
        let _ = f.seek(SeekFrom::Start(len.saturating_sub(4096)));
        let mut buf = Vec::new();
        let _ = f.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf);
        let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
        if lines.is_empty() {
            return String::new();
        }
        let tail = &lines[lines.len().saturating_sub(8)..];
        format!(
            "; last lines of {}:\n  {}",
            path.display(),
            tail.join("\n  ")
        )
    }

    pub(super) fn reap(&mut self, now: Duration) {
        for i in 0..self.procs.len() {
            let Some(st) = self.procs[i].run.as_mut().and_then(Running::try_exit) else {
                continue;
            };
            let r = self.procs[i].run.take().expect("checked");
            let name = self.procs[i].spec.name.clone();
            let uptime = r.started.elapsed();
            self.procs[i].exits += 1;
            self.monitor.process_died(&name, now);
            let desc = process::describe(&st);
            let signalled = std::mem::take(&mut self.procs[i].signalled);
            let is_field = self.cfg.finish_with.as_deref() == Some(name.as_str());
            if is_field {
                use std::os::unix::process::ExitStatusExt as _;
                self.field_exit = Some(super::FieldExit {
                    code: st.code(),
                    signal: st.signal(),
                    before_kernel_done: !self.job_done,
                    stopped_by_supervisor: false,
                });
            } else if let Some(sig) = std::os::unix::process::ExitStatusExt::signal(&st)
                && !signalled
            {
                self.foreign_signals.push(format!(
                    "{name} (signal {sig}) after {:.1} s",
                    uptime.as_secs_f64()
                ));
            }
            if self.starting {
                // no restart: the stack is not up, and the operator needs the cause now
                self.say(&format!("{name} exited during start-up ({desc})"));
                self.procs[i].gave_up = true;
                if self.startup_exit.is_none() {
                    self.startup_exit = Some(RunError::StartupExit {
                        name,
                        status: desc,
                        log: self.log_tail(i),
                    });
                }
                continue;
            }
            if is_field && st.success() {
                if self.job_done {
                    self.say(&format!("{name} finished ({desc})"));
                    self.finished = true;
                } else {
                    // its end is not the job's: the kernel never said it was done
                    let msg = format!("{name} exited ({desc}) before the kernel ended the job");
                    self.say(&format!("{msg}; the run ends"));
                    self.end_by(msg);
                    self.shutdown = true;
                }
                continue;
            }
            self.say(&format!(
                "{name} exited ({desc}) after {:.3} s",
                uptime.as_secs_f64()
            ));
            if self.procs[i].spec.kind == ProcessKind::Sim {
                self.field_lost(i);
            }
            self.schedule_restart(i, uptime);
            if self.procs[i].spec.kind == ProcessKind::Sim
                && self.procs[i].gave_up
                && !self.shutdown
            {
                // The simulated world is gone and does not come back: no device to
                // drive, nothing to re-arm for. End the run, with a failure.
                let msg = format!(
                    "{name} (simulation) exited ({desc}) and is not restarted (restart = false); the run ends"
                );
                self.say(&msg);
                self.end_by(format!("{name} (simulation) exited ({desc})"));
                self.failure = Some(msg);
                self.shutdown = true;
            }
            // not restarting, or not before the return window closes: waiting for the
            // window would only delay the stop
            let back_by = self.procs[i]
                .restart_at
                .map(|t| t.saturating_duration_since(Instant::now()));
            if back_by.is_none_or(|d| d >= self.wall.bridge_return) {
                self.monitor.process_lost(&name, now);
            }
        }
    }

    /// The field (simulator) died: the devices behind every process that waited for it
    /// are gone. Its ready file may be stale after a SIGKILL, so remove it; stop those
    /// processes, they restart (with backoff) once the restarted field is ready again.
    pub(super) fn field_lost(&mut self, sim: usize) {
        for j in 0..self.procs.len() {
            if j == sim {
                continue;
            }
            let Some(w) = self.procs[j].spec.wait_path.clone() else {
                continue;
            };
            let name = self.procs[j].spec.name.clone();
            let _ = std::fs::remove_file(self.vars_path(&w, &name));
            if let Some(r) = &self.procs[j].run {
                self.say(&format!("{name}: its field is gone, restarting it"));
                r.signal(libc::SIGTERM);
                self.procs[j].signalled = true;
            }
        }
    }

    pub(super) fn schedule_restart(&mut self, i: usize, uptime: Duration) {
        let p = &mut self.procs[i];
        if !p.spec.restart || self.shutdown {
            p.gave_up = true;
            return;
        }
        match p.backoff.on_exit(uptime) {
            Some(d) => p.restart_at = Some(Instant::now() + d),
            None => {
                p.gave_up = true;
                let msg = format!("{}: restart limit reached, not restarting", p.spec.name);
                self.say(&msg);
            }
        }
    }

    pub(super) fn restarts(&mut self) {
        let now = self.clock.now();
        for i in 0..self.procs.len() {
            let due = self.procs[i]
                .restart_at
                .is_some_and(|t| Instant::now() >= t);
            if !due || self.procs[i].run.is_some() {
                continue;
            }
            // a bridge restarts only when its field is ready (again)
            if let Some(w) = self.procs[i].spec.wait_path.clone()
                && !self
                    .vars_path(&w, &self.procs[i].spec.name.clone())
                    .exists()
            {
                continue;
            }
            self.procs[i].restart_at = None;
            let exec = self.procs[i].exec.clone();
            match self.spawn_idx(i, &exec) {
                Ok(r) => {
                    let name = self.procs[i].spec.name.clone();
                    self.say(&format!(
                        "restarted {name} (pid {}, restart {})",
                        r.pid(),
                        self.procs[i].backoff.restarts
                    ));
                    self.procs[i].run = Some(r);
                    self.monitor.process_started(&name, now);
                    if self.procs[i].hb.is_none() {
                        self.monitor.process_running(&name);
                    }
                }
                Err(e) => {
                    self.say(&format!("restart failed: {e}"));
                    self.schedule_restart(i, Duration::ZERO);
                }
            }
        }
    }

    pub(super) fn judge_hung(&mut self, now: Duration) {
        for name in self.monitor.hung(now) {
            if let Some(i) = self.procs.iter().position(|p| p.spec.name == name)
                && let Some(r) = &self.procs[i].run
            {
                // a stopped or hung process still looks alive to the OS: kill it so it
                // gets reaped and restarted
                self.say(&format!(
                    "{name} missed its heartbeat deadline: killing pid {} (SIGKILL)",
                    r.pid()
                ));
                // SIGKILL alone ends a stopped process too; a SIGCONT first would let
                // it run (and write a stale frame) before the kill lands
                r.signal(libc::SIGKILL);
                self.procs[i].signalled = true;
                self.monitor.process_hung(&name, now);
            }
        }
    }

    pub(super) fn scan_nodes(&mut self, now: Duration) {
        for (dead, cleaned) in self.scanner.poll() {
            self.on_dead_nodes(now, dead, cleaned);
        }
        // Anyone else publishing on `safety` is an intruder: named, and a stop.
        let intruders = self.link.safety_intruders();
        let what = intruders.first().map(|(pid, id)| {
            let by = pid.map_or_else(|| "an unknown process".to_string(), |p| format!("pid {p}"));
            format!(
                "second publisher on safety by {by} ({id}; {} in all)",
                intruders.len()
            )
        });
        if what.is_some() && what != self.monitor.intrusion("safety-publisher") {
            self.say(&format!(
                "INTRUSION: {}",
                what.as_deref().unwrap_or_default()
            ));
        }
        self.monitor.set_intrusion("safety-publisher", what);
    }

    pub(super) fn on_dead_nodes(&mut self, now: Duration, dead: Vec<String>, cleaned: usize) {
        for node in dead {
            // node name fieldctl/<instance>/<role>/<id>
            let mut parts = node.rsplitn(3, '/');
            let (Some(id), Some(role)) = (parts.next(), parts.next()) else {
                continue;
            };
            for p in &self.procs {
                if p.spec
                    .heartbeat
                    .as_ref()
                    .is_some_and(|(r, i)| r == role && i == id)
                    && p.run.is_none()
                {
                    self.monitor.process_died(&p.spec.name, now);
                }
            }
        }
        if cleaned > 0 {
            self.say(&format!(
                "cleaned stale iceoryx2 resources of {cleaned} dead node(s)"
            ));
        }
    }

    pub(super) fn pid_of(&self, i: usize) -> Vec<u32> {
        let mut v: Vec<u32> = self.procs[i].run.iter().map(|r| r.pid()).collect();
        if let Some(sw) = &self.swap
            && sw.idx == i
        {
            v.extend(sw.old.iter().chain(sw.new.iter()).map(|r| r.pid()));
        }
        v
    }
}
