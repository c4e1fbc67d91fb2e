//! Clock discipline: the latency budget is counted from the receiver's measurement epoch,
//! so CLOCK_REALTIME must agree with GNSS time (docs/deployment.md, "Clock discipline").
//! The kernel's NTP state (`adjtimex(2)`, read only) and chrony's tracking.

use std::fs;
use std::path::{Path, PathBuf};

use super::{Finding, Status};

/// `adjtimex(2)` return values (the clock state) and `status` bits, from
/// `<linux/timex.h>` (kernel ABI; the same on every architecture).
pub mod timex {
    pub const TIME_OK: i32 = 0;
    pub const TIME_INS: i32 = 1;
    pub const TIME_DEL: i32 = 2;
    pub const TIME_OOP: i32 = 3;
    pub const TIME_WAIT: i32 = 4;
    pub const TIME_ERROR: i32 = 5;

    pub const STA_PLL: i32 = 0x0001;
    pub const STA_PPSFREQ: i32 = 0x0002;
    pub const STA_PPSTIME: i32 = 0x0004;
    pub const STA_FLL: i32 = 0x0008;
    pub const STA_INS: i32 = 0x0010;
    pub const STA_DEL: i32 = 0x0020;
    pub const STA_UNSYNC: i32 = 0x0040;
    pub const STA_FREQHOLD: i32 = 0x0080;
    pub const STA_PPSSIGNAL: i32 = 0x0100;
    pub const STA_PPSJITTER: i32 = 0x0200;
    pub const STA_PPSWANDER: i32 = 0x0400;
    pub const STA_PPSERROR: i32 = 0x0800;
    pub const STA_CLOCKERR: i32 = 0x1000;
    pub const STA_NANO: i32 = 0x2000;

    /// The PPS-related bits, by name.
    pub const PPS_BITS: [(i32, &str); 6] = [
        (STA_PPSSIGNAL, "PPSSIGNAL"),
        (STA_PPSFREQ, "PPSFREQ"),
        (STA_PPSTIME, "PPSTIME"),
        (STA_PPSJITTER, "PPSJITTER"),
        (STA_PPSWANDER, "PPSWANDER"),
        (STA_PPSERROR, "PPSERROR"),
    ];
}

/// The kernel's NTP state, as `adjtimex(2)` with `modes = 0` (read only) reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KernelClock {
    /// Return value of `adjtimex`: `TIME_OK` .. `TIME_ERROR`.
    pub state: i32,
    /// `timex.status` bits (`STA_*`).
    pub status: i32,
    /// Phase offset still to be corrected, ns (µs in the struct unless `STA_NANO`).
    pub offset_ns: i64,
    /// Maximum error bound set by the time daemon and grown by the kernel (500 ppm), µs.
    pub maxerror_us: i64,
    /// Estimated error, µs.
    pub esterror_us: i64,
    /// Frequency correction, ppm.
    pub freq_ppm: f64,
    /// PPS jitter, ns (kernel PPS discipline only).
    pub pps_jitter_ns: i64,
    /// PPS calibration intervals / errors / jitter limit exceeded / stability exceeded.
    pub pps_counts: [i64; 4],
}

impl KernelClock {
    /// From a `timex` filled by `adjtimex(2)` and its return value.
    // `c_long` is `i64` here but `i32` on 32-bit targets
    #[allow(clippy::useless_conversion)]
    pub fn from_timex(state: libc::c_int, tx: &libc::timex) -> Self {
        let nano = tx.status & timex::STA_NANO != 0;
        let to_ns = |v: i64| if nano { v } else { v.saturating_mul(1000) };
        KernelClock {
            state,
            status: tx.status,
            offset_ns: to_ns(i64::from(tx.offset)),
            maxerror_us: i64::from(tx.maxerror),
            esterror_us: i64::from(tx.esterror),
            freq_ppm: tx.freq as f64 / 65536.0,
            pps_jitter_ns: to_ns(i64::from(tx.jitter)),
            pps_counts: [
                i64::from(tx.calcnt),
                i64::from(tx.errcnt),
                i64::from(tx.jitcnt),
                i64::from(tx.stbcnt),
            ],
        }
    }

    /// The kernel says the clock is not synchronised.
    pub fn unsynchronised(&self) -> bool {
        self.status & timex::STA_UNSYNC != 0
    }

    /// Error bound of CLOCK_REALTIME, ms: the maximum error plus the offset still to be
    /// slewed.
    pub fn error_ms(&self) -> f64 {
        self.maxerror_us as f64 / 1e3 + (self.offset_ns as f64 / 1e6).abs()
    }

    /// A leap second is announced (`STA_INS`/`STA_DEL`) or being inserted.
    pub fn leap(&self) -> Option<&'static str> {
        match self.state {
            timex::TIME_OOP => return Some("leap second in progress"),
            timex::TIME_WAIT => return Some("leap second just occurred"),
            _ => {}
        }
        if self.status & timex::STA_INS != 0 {
            Some("leap second insertion pending at the end of the UTC day")
        } else if self.status & timex::STA_DEL != 0 {
            Some("leap second deletion pending at the end of the UTC day")
        } else {
            None
        }
    }
}

/// Read the kernel's NTP state (`adjtimex` with `modes = 0`: changes nothing, needs no
/// privilege).
pub fn read_kernel_clock() -> Result<KernelClock, String> {
    // SAFETY: an all-zero timex is a valid value (modes = 0: read only).
    let mut tx: libc::timex = unsafe { std::mem::zeroed() };
    // SAFETY: adjtimex fills the one timex struct we own.
    let state = unsafe { libc::adjtimex(&mut tx) };
    if state < 0 {
        return Err(format!("adjtimex: {}", std::io::Error::last_os_error()));
    }
    Ok(KernelClock::from_timex(state, &tx))
}

/// Clock error limits against the latency budget.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockLimits {
    /// Sensor-epoch-to-drive-ack budget, ms.
    pub budget_ms: f64,
    /// Above this the clock check warns, ms.
    pub warn_ms: f64,
    /// Above this the clock check fails, ms.
    pub fail_ms: f64,
}

/// Default budget, ms (`[budget] total_ms`).
pub const DEFAULT_BUDGET_MS: f64 = 440.0;

impl ClockLimits {
    /// `warn` above budget / 44 (10 ms of 440 ms, 2.3 %), `fail` above the
    /// clock-discipline tolerance, budget / 10 (44 ms of 440 ms): the same figure the
    /// rtk-bridge refuses receiver leads beyond (`[clock] max_lead_ms`, default
    /// [`fieldctl_app::clock_discipline::DEFAULT_MAX_LEAD_MS`]).
    pub fn for_budget(budget_ms: f64) -> Self {
        ClockLimits {
            budget_ms,
            warn_ms: budget_ms / 44.0,
            fail_ms: fieldctl_app::clock_discipline::tolerance_ms(budget_ms),
        }
    }

    pub(super) fn describe(&self) -> String {
        format!(
            "warn > {:.1} ms, fail > {:.1} ms of the {:.0} ms budget (the rtk-bridge's \
             clock tolerance, [clock] max_lead_ms)",
            self.warn_ms, self.fail_ms, self.budget_ms
        )
    }

    pub(super) fn grade(&self, error_ms: f64) -> Status {
        if !error_ms.is_finite() || error_ms > self.fail_ms {
            Status::Fail
        } else if error_ms > self.warn_ms {
            Status::Warn
        } else {
            Status::Ok
        }
    }
}

pub(super) const CLOCK_FIX: &str = "discipline the clock to the RTK receiver: chrony with the receiver's NMEA \
                         and PPS as refclocks (deploy/etc/chrony/conf.d/fieldctl-gnss.conf, \
                         docs/deployment.md 'Clock discipline'); a receiver without usable time \
                         needs [clock] source = \"arrival\" in its rtk-bridge config";

pub(super) fn fmt_ms(ms: f64) -> String {
    if ms.abs() < 1.0 {
        format!("{:.3} ms", ms)
    } else {
        format!("{:.1} ms", ms)
    }
}

/// The kernel's clock state against the limits: `fail` when unsynchronised or the error
/// bound is above `fail_ms`, `warn` above `warn_ms`, on `TIME_ERROR` (e.g. a PPS
/// discipline without its signal) and on a pending leap second.
pub fn evaluate_kernel_clock(k: &KernelClock, lim: &ClockLimits) -> Finding {
    const CHECK: &str = "clock-sync";
    let mut parts = Vec::new();
    parts.push(if k.unsynchronised() {
        "NOT synchronised (STA_UNSYNC)".to_string()
    } else {
        "synchronised".to_string()
    });
    parts.push(format!(
        "max error {}, est. error {}, offset {}, freq {:+.3} ppm",
        fmt_ms(k.maxerror_us as f64 / 1e3),
        fmt_ms(k.esterror_us as f64 / 1e3),
        fmt_ms(k.offset_ns as f64 / 1e6),
        k.freq_ppm
    ));
    let pps: Vec<&str> = timex::PPS_BITS
        .iter()
        .filter(|(b, _)| k.status & b != 0)
        .map(|(_, n)| *n)
        .collect();
    if !pps.is_empty() || k.pps_counts.iter().any(|&c| c != 0) {
        let bits = if pps.is_empty() {
            "no PPS bits".to_string()
        } else {
            pps.join("|")
        };
        parts.push(format!(
            "kernel PPS: {bits}, jitter {}, cal/err/jit/stb {}/{}/{}/{}",
            fmt_ms(k.pps_jitter_ns as f64 / 1e6),
            k.pps_counts[0],
            k.pps_counts[1],
            k.pps_counts[2],
            k.pps_counts[3]
        ));
    }
    let mut status = if k.unsynchronised() {
        Status::Fail
    } else {
        lim.grade(k.error_ms())
    };
    if k.state == timex::TIME_ERROR && !k.unsynchronised() {
        parts.push("clock state TIME_ERROR".to_string());
        status = status.max(Status::Warn);
    }
    if let Some(l) = k.leap() {
        parts.push(l.to_string());
        status = status.max(Status::Warn);
    }
    parts.push(lim.describe());
    let detail = parts.join("; ");
    match status {
        Status::Ok => Finding::ok(CHECK, detail),
        s => Finding {
            check: CHECK,
            status: s,
            detail,
            fix: Some(CLOCK_FIX.to_string()),
        },
    }
}

/// Leap status of `chronyc tracking`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChronyLeap {
    Normal,
    InsertSecond,
    DeleteSecond,
    NotSynchronised,
    Other(String),
}

impl ChronyLeap {
    pub(super) fn parse(s: &str) -> Self {
        match s.trim().to_ascii_lowercase().as_str() {
            "normal" => ChronyLeap::Normal,
            "insert second" => ChronyLeap::InsertSecond,
            "delete second" => ChronyLeap::DeleteSecond,
            "not synchronised" | "not synchronized" | "unsynchronised" | "unsynchronized" => {
                ChronyLeap::NotSynchronised
            }
            _ => ChronyLeap::Other(s.trim().to_string()),
        }
    }
}

/// One `chronyc -c tracking` line (seconds and ppm as chrony prints them).
#[derive(Debug, Clone, PartialEq)]
pub struct ChronyTracking {
    pub ref_id: u32,
    /// Reference name or address (`NMEA`, `PPS`, `192.0.2.1`); may be empty.
    pub name: String,
    pub stratum: u32,
    /// Time of the last measurement, s since the Unix epoch.
    pub ref_time_s: f64,
    /// Current offset of the system clock (chrony's sign: positive = slow), s.
    pub system_offset_s: f64,
    pub last_offset_s: f64,
    pub rms_offset_s: f64,
    pub freq_ppm: f64,
    pub residual_freq_ppm: f64,
    pub skew_ppm: f64,
    pub root_delay_s: f64,
    pub root_dispersion_s: f64,
    pub update_interval_s: f64,
    pub leap: ChronyLeap,
}

impl ChronyTracking {
    /// |system time offset| + RMS offset, ms.
    pub fn error_ms(&self) -> f64 {
        (self.system_offset_s.abs() + self.rms_offset_s.abs()) * 1e3
    }
}

/// Parse the CSV of `chronyc -c tracking`: RefID (hex), name/IP, stratum, ref time
/// (epoch s), system time offset, last offset, RMS offset (s), frequency, residual
/// frequency, skew (ppm), root delay, root dispersion, update interval (s), leap status.
/// The first non-empty line counts; a name containing commas is tolerated (the other 13
/// fields are taken from both ends).
pub fn parse_chrony_tracking(csv: &str) -> Result<ChronyTracking, String> {
    let line = csv
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .ok_or("empty output")?;
    let f: Vec<&str> = line.split(',').map(str::trim).collect();
    if f.len() < 14 {
        return Err(format!(
            "{} fields, expected 14 in {line:?} (chronyc -c tracking)",
            f.len()
        ));
    }
    let n = f.len();
    let tail = &f[n - 12..];
    let num = |i: usize, what: &str| -> Result<f64, String> {
        tail[i]
            .parse::<f64>()
            .map_err(|_| format!("bad {what} {:?} in {line:?}", tail[i]))
    };
    Ok(ChronyTracking {
        ref_id: u32::from_str_radix(f[0], 16)
            .map_err(|_| format!("bad reference ID {:?} in {line:?}", f[0]))?,
        name: f[1..n - 12].join(","),
        stratum: tail[0]
            .parse()
            .map_err(|_| format!("bad stratum {:?} in {line:?}", tail[0]))?,
        ref_time_s: num(1, "reference time")?,
        system_offset_s: num(2, "system time offset")?,
        last_offset_s: num(3, "last offset")?,
        rms_offset_s: num(4, "RMS offset")?,
        freq_ppm: num(5, "frequency")?,
        residual_freq_ppm: num(6, "residual frequency")?,
        skew_ppm: num(7, "skew")?,
        root_delay_s: num(8, "root delay")?,
        root_dispersion_s: num(9, "root dispersion")?,
        update_interval_s: num(10, "update interval")?,
        leap: ChronyLeap::parse(tail[11]),
    })
}

/// chrony's tracking against the limits: `fail` / `warn` when |offset| + RMS offset is
/// above the limits, `warn` when chronyd is not synchronised or a leap second is pending.
pub fn evaluate_chrony(t: &ChronyTracking, lim: &ClockLimits) -> Finding {
    const CHECK: &str = "chrony";
    let name = if t.name.is_empty() {
        format!("{:08X}", t.ref_id)
    } else {
        t.name.clone()
    };
    let mut detail = format!(
        "reference {name} stratum {}, system offset {}, RMS offset {}, root delay {}, \
         root dispersion {}, leap {}",
        t.stratum,
        fmt_ms(t.system_offset_s * 1e3),
        fmt_ms(t.rms_offset_s * 1e3),
        fmt_ms(t.root_delay_s * 1e3),
        fmt_ms(t.root_dispersion_s * 1e3),
        match &t.leap {
            ChronyLeap::Normal => "normal",
            ChronyLeap::InsertSecond => "insert second pending",
            ChronyLeap::DeleteSecond => "delete second pending",
            ChronyLeap::NotSynchronised => "not synchronised",
            ChronyLeap::Other(s) => s.as_str(),
        }
    );
    let status = match t.leap {
        ChronyLeap::NotSynchronised => Status::Warn,
        ChronyLeap::InsertSecond | ChronyLeap::DeleteSecond | ChronyLeap::Other(_) => {
            lim.grade(t.error_ms()).max(Status::Warn)
        }
        ChronyLeap::Normal => lim.grade(t.error_ms()),
    };
    if t.stratum > 1 && t.leap != ChronyLeap::NotSynchronised {
        detail.push_str(" (a network server, not a local GNSS refclock)");
    }
    detail.push_str(&format!(
        "; |offset| + RMS {}; {}",
        fmt_ms(t.error_ms()),
        lim.describe()
    ));
    match status {
        Status::Ok => Finding::ok(CHECK, detail),
        s => Finding {
            check: CHECK,
            status: s,
            detail,
            fix: Some(CLOCK_FIX.to_string()),
        },
    }
}

/// How long `chronyc` may take before it is killed.
pub const CHRONYC_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// `program` found in a `PATH`-style list of directories.
pub fn find_in_path(program: &str, path: &std::ffi::OsStr) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    std::env::split_paths(path)
        .map(|d| d.join(program))
        .find(|p| fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0))
}

/// Run `<chronyc> -n -c tracking`, killed after `timeout`; returns its stdout.
pub fn run_chronyc(chronyc: &Path, timeout: std::time::Duration) -> Result<String, String> {
    use std::process::{Command, Stdio};
    let spawn = || {
        Command::new(chronyc)
            .args(["-n", "-c", "tracking"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
    };
    // a just-written executable can be busy while another thread forks (ETXTBSY)
    let mut child = {
        let mut tries = 0;
        loop {
            match spawn() {
                Err(e) if e.raw_os_error() == Some(libc::ETXTBSY) && tries < 20 => {
                    tries += 1;
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                r => break r.map_err(|e| format!("cannot run {}: {e}", chronyc.display()))?,
            }
        }
    };
    let start = std::time::Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if start.elapsed() >= timeout => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!(
                    "{} did not answer within {:.1} s (killed)",
                    chronyc.display(),
                    timeout.as_secs_f64()
                ));
            }
            Ok(None) => std::thread::sleep(std::time::Duration::from_millis(20)),
            Err(e) => return Err(format!("waiting for {}: {e}", chronyc.display())),
        }
    }
    let out = child
        .wait_with_output()
        .map_err(|e| format!("reading {}: {e}", chronyc.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let err = err
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty())
            .unwrap_or("");
        return Err(format!(
            "{} failed ({}): {err}",
            chronyc.display(),
            out.status
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The `chrony` finding: absent is fine (the kernel state is the verdict), a chronyc
/// that fails or hangs is a warning.
pub fn check_chrony(chronyc: Option<&Path>, lim: &ClockLimits) -> Finding {
    const CHECK: &str = "chrony";
    let Some(chronyc) = chronyc else {
        return Finding::ok(
            CHECK,
            "chronyc not on PATH: no chrony tracking (the kernel state above is the verdict)",
        );
    };
    match run_chronyc(chronyc, CHRONYC_TIMEOUT).and_then(|o| parse_chrony_tracking(&o)) {
        Ok(t) => evaluate_chrony(&t, lim),
        Err(e) => Finding::warn(
            CHECK,
            e,
            "start chronyd ('systemctl enable --now chrony') and check 'chronyc tracking'",
        ),
    }
}

/// Both clock findings for this host.
pub fn check_clock(lim: &ClockLimits) -> Vec<Finding> {
    let kernel = match read_kernel_clock() {
        Ok(k) => evaluate_kernel_clock(&k, lim),
        Err(e) => Finding::warn("clock-sync", e, CLOCK_FIX),
    };
    let path = std::env::var_os("PATH").unwrap_or_default();
    let chronyc = find_in_path("chronyc", &path);
    vec![kernel, check_chrony(chronyc.as_deref(), lim)]
}
