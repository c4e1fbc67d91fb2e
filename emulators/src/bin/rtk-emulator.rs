//! rtk-emulator: streams a scripted static or moving pose as real receiver bytes
//! over a pseudo-terminal or TCP, for tests and commissioning.
//!
//! It prints one line on stdout when ready: `pty <slave path>`, `tcp <addr>`
//! (listening) or `dial <addr>`, then streams until `--duration` or SIGTERM/SIGINT
//! (exit 0; the latch of `fieldctl_app::signals`).
//!
//! Script events (`--event`, repeatable) take effect at a time in seconds from
//! the start: `5:quality=float`, `8:heading=none`, `12:silent=2.5` (send nothing
//! for 2.5 s), `20:quality=fixed`, `3:clock=550` (the receiver's clock runs 550 ms
//! ahead from then on; negative: behind; `clock=0` puts it right), `4:glitch=3600000`
//! (one epoch stamped 1 h ahead, the next ones right again).
//! `--clock-offset-ms` sets the clock error from the start.
#![forbid(unsafe_code)]

use std::io::Write as _;
use std::net::TcpListener;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use clap::Parser;
use fieldctl_codecs::gnss::FixQuality;
use fieldctl_codecs::gnss::nmea::AttitudeSentence;
use fieldctl_codecs::gnss::unicore::HeadingLog;
use fieldctl_emulators::gnss::{
    Dropout, EmulatorConfig, GnssTime, MAX_EPOCH_BYTES, RtkEmulator, Truth,
};
use io_bridge::gnss::bridge::MESSAGE_NAMES;
use io_bridge::transport::{Backoff, Link, PtyPair, TcpClientLink, TcpLink};
use rt_core::geodesy::{Enu, EnuFrame, Lla};

#[derive(Parser, Debug)]
#[command(about = "RTK receiver emulator (NMEA / Unicore / UBX over a pty or TCP)")]
struct Args {
    /// Create a pseudo-terminal and print its slave path.
    #[arg(long, conflicts_with_all = ["tcp_listen", "tcp_connect"])]
    pty: bool,
    /// With --pty: also symlink the slave at this path (replacing an old link), so a
    /// bridge configured with a fixed path finds the new pty after a restart.
    #[arg(long, requires = "pty")]
    pty_link: Option<std::path::PathBuf>,
    /// Listen on this address (e.g. 127.0.0.1:0) and stream to one client at a time.
    #[arg(long)]
    tcp_listen: Option<String>,
    /// Dial this address like a 4G DTU, reconnecting when it drops.
    #[arg(long, conflicts_with = "tcp_listen")]
    tcp_connect: Option<String>,
    /// Messages per epoch, comma-separated (names as in the bridge config).
    #[arg(long, default_value = "gga,rmc,hdt,gst")]
    messages: String,
    /// Which heading log "headinga"/"uniheadinga" in --messages means is taken from
    /// the name itself; this sets the talker of NMEA sentences.
    #[arg(long, default_value = "GN")]
    talker: String,
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Start position, degrees and ellipsoidal height in m.
    #[arg(long, default_value_t = 34.2611, allow_negative_numbers = true)]
    lat: f64,
    #[arg(long, default_value_t = 108.9422, allow_negative_numbers = true)]
    lon: f64,
    #[arg(long, default_value_t = 400.0, allow_negative_numbers = true)]
    height: f64,
    /// Baseline heading and direction of travel, degrees clockwise from north.
    #[arg(long, default_value_t = 90.0)]
    heading: f64,
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pitch: f64,
    /// Ground speed along the heading, m/s (0 = static).
    #[arg(long, default_value_t = 0.0)]
    speed: f64,
    #[arg(long, default_value_t = 2.0)]
    baseline: f64,
    /// Initial fix quality: fixed, float, dgps, single, none.
    #[arg(long, default_value = "fixed")]
    quality: String,
    /// Scripted changes "T:key=value" (quality=, heading=, silent=SECONDS).
    #[arg(long = "event")]
    events: Vec<String>,
    /// Stop after this many seconds (default: run until killed).
    #[arg(long)]
    duration: Option<f64>,
    /// Fault injection: corrupt one byte of every Nth epoch (checksum errors).
    #[arg(long)]
    corrupt_every: Option<u32>,
    /// Fault injection: cut every Nth epoch short in the middle of a sentence.
    #[arg(long)]
    truncate_every: Option<u32>,
    /// Fault injection: send 16 bytes of noise before every Nth epoch.
    #[arg(long)]
    noise_every: Option<u32>,
    /// Fault injection: the receiver's clock is this many ms ahead of true time
    /// (negative: behind), -86400000..=86400000.
    #[arg(long, default_value = "0", allow_negative_numbers = true, value_parser = parse_offset)]
    clock_offset_ms: i64,
}

#[derive(Debug, Clone, Copy)]
enum Action {
    Quality(FixQuality),
    HeadingQuality(FixQuality),
    Silent(f64),
    /// Receiver clock error from now on, ms.
    Clock(i64),
    /// One epoch's time off by this much, ms.
    Glitch(i64),
}

fn parse_quality(s: &str) -> Result<FixQuality> {
    Ok(match s {
        "fixed" => FixQuality::RtkFixed,
        "float" => FixQuality::RtkFloat,
        "dgps" => FixQuality::Differential,
        "single" => FixQuality::Autonomous,
        "none" => FixQuality::NoFix,
        _ => bail!("quality {s:?}: allowed fixed, float, dgps, single, none"),
    })
}

/// A receiver clock error in ms, at most a day either way.
fn parse_offset(v: &str) -> Result<i64> {
    let ms: i64 = v
        .parse()
        .with_context(|| format!("{v:?}: clock offset in whole ms"))?;
    if ms.abs() > 86_400_000 {
        bail!("{v:?}: clock offset allowed -86400000..=86400000 ms (a day)");
    }
    Ok(ms)
}

fn parse_event(s: &str) -> Result<(f64, Action)> {
    let (t, kv) = s
        .split_once(':')
        .with_context(|| format!("event {s:?}: expected T:key=value"))?;
    let t: f64 = t
        .parse()
        .with_context(|| format!("event {s:?}: bad time"))?;
    let (k, v) = kv
        .split_once('=')
        .with_context(|| format!("event {s:?}: expected key=value"))?;
    let a = match k {
        "quality" => Action::Quality(parse_quality(v)?),
        "heading" => Action::HeadingQuality(parse_quality(v)?),
        "silent" => Action::Silent(v.parse().with_context(|| format!("event {s:?}: seconds"))?),
        "clock" => Action::Clock(parse_offset(v).with_context(|| format!("event {s:?}"))?),
        "glitch" => Action::Glitch(parse_offset(v).with_context(|| format!("event {s:?}"))?),
        _ => bail!("event {s:?}: key must be quality, heading, silent, clock or glitch"),
    };
    Ok((t, a))
}

/// Where the bytes go.
enum Out {
    Pty(io_bridge::transport::PtyMasterLink),
    Listen(TcpListener, Option<TcpLink>),
    Dial(TcpClientLink),
}

impl Out {
    fn send(&mut self, bytes: &[u8]) {
        let timeout = Duration::from_millis(50);
        match self {
            Out::Pty(l) => {
                // A full pty buffer means nobody reads; drop the epoch like a UART would.
                let _ = l.write_all_timeout(bytes, timeout);
            }
            Out::Listen(listener, client) => {
                if let Ok((s, peer)) = listener.accept() {
                    eprintln!("rtk-emulator: client {peer} connected");
                    *client = TcpLink::new(s).ok();
                }
                if let Some(c) = client
                    && c.write_all_timeout(bytes, timeout).is_err()
                {
                    eprintln!("rtk-emulator: client gone");
                    *client = None;
                }
            }
            Out::Dial(l) => {
                let _ = l.write_all_timeout(bytes, timeout);
            }
        }
    }
}

/// GPS time now, rounded down to the epoch period.
fn gps_now(period_ms: u32, leap: u8) -> GnssTime {
    let unix_ms = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0);
    // GPS epoch 1980-01-06 is 315964800 s after the Unix epoch.
    let gps_ms = unix_ms.saturating_sub(315_964_800_000) + u64::from(leap) * 1000;
    let gps_ms = gps_ms - gps_ms % u64::from(period_ms.max(1));
    GnssTime {
        gps_week: (gps_ms / 604_800_000) as u16,
        gps_tow_ms: (gps_ms % 604_800_000) as u32,
        leap_seconds: leap,
    }
}

fn main() -> std::process::ExitCode {
    fieldctl_ipc::exit::exit_code(try_main())
}

fn try_main() -> Result<()> {
    // First: SIGTERM/SIGINT end the stream cleanly (exit 0), like every process.
    fieldctl_app::signals::install().context("installing signal handlers")?;
    let args = Args::parse();
    if !(0.1..=100.0).contains(&args.rate_hz) {
        bail!("--rate-hz {}: allowed 0.1..=100", args.rate_hz);
    }
    let (mut emu, events) = emulator_of(&args)?;
    let origin = Lla::from_deg(args.lat, args.lon, args.height)
        .map_err(|e| anyhow::anyhow!("--lat/--lon/--height: {e}"))?;
    let frame = EnuFrame::new(origin);
    let mut out = open_output(&args)?;
    std::io::stdout().flush()?;
    stream(&args, &mut emu, &events, &frame, &mut out)
}

/// `--messages` as the output bit set, the heading log and the attitude sentence
/// their names select.
fn parse_messages(spec: &str) -> Result<(u16, HeadingLog, AttitudeSentence)> {
    let mut outputs = 0u16;
    let mut heading_log = HeadingLog::UniHeading;
    let mut attitude = AttitudeSentence::Hpr;
    for m in spec.split(',').map(str::trim).filter(|m| !m.is_empty()) {
        let bit = MESSAGE_NAMES
            .iter()
            .find(|(n, _)| *n == m)
            .map(|&(_, b)| b)
            .with_context(|| format!("--messages: unknown {m:?}"))?;
        match m {
            "headinga" => heading_log = HeadingLog::Heading,
            "dualantennaheadinga" => heading_log = HeadingLog::DualAntennaHeading,
            "tra" => attitude = AttitudeSentence::Tra,
            _ => {}
        }
        outputs |= bit;
    }
    Ok((outputs, heading_log, attitude))
}

/// The emulator the arguments describe, at its initial quality, and the script
/// events sorted by time.
fn emulator_of(args: &Args) -> Result<(RtkEmulator, Vec<(f64, Action)>)> {
    let (outputs, heading_log, attitude) = parse_messages(&args.messages)?;
    if args.talker.len() != 2 || !args.talker.bytes().all(|b| b.is_ascii_uppercase()) {
        bail!(
            "--talker {:?}: two upper-case letters (GP, GN, GL, GA, GB)",
            args.talker
        );
    }
    let tb = args.talker.as_bytes();
    let mut events = args
        .events
        .iter()
        .map(|e| parse_event(e))
        .collect::<Result<Vec<_>>>()?;
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut emu = RtkEmulator::new(EmulatorConfig {
        outputs,
        talker: fieldctl_codecs::gnss::Talker::from_bytes([tb[0], tb[1]]),
        heading_log,
        attitude_sentence: attitude,
        baseline_m: args.baseline,
        ..EmulatorConfig::default()
    });
    let q0 = parse_quality(&args.quality)?;
    emu.set_quality(q0);
    emu.set_heading_quality(q0);
    Ok((emu, events))
}

/// Opens the pty, listener or dialler and prints the ready line for it.
fn open_output(args: &Args) -> Result<Out> {
    Ok(if args.pty {
        let pair = PtyPair::open()?;
        if let Some(link) = &args.pty_link {
            // Build the link beside the target name and rename it over, so a bridge
            // never sees the path missing.
            let tmp = link.with_extension("tmp-link");
            let _ = std::fs::remove_file(&tmp);
            std::os::unix::fs::symlink(pair.slave_path(), &tmp)
                .with_context(|| format!("symlink {}", tmp.display()))?;
            std::fs::rename(&tmp, link).with_context(|| format!("rename to {}", link.display()))?;
        }
        println!("pty {}", pair.slave_path().display());
        Out::Pty(pair.into_master_link())
    } else if let Some(addr) = &args.tcp_listen {
        let l = TcpListener::bind(addr).with_context(|| format!("listen on {addr}"))?;
        l.set_nonblocking(true)?;
        println!("tcp {}", l.local_addr()?);
        Out::Listen(l, None)
    } else if let Some(addr) = &args.tcp_connect {
        println!("dial {addr}");
        Out::Dial(TcpClientLink::new(
            addr.clone(),
            Duration::from_millis(200),
            Backoff::new(Duration::from_millis(50), Duration::from_millis(1000)),
        ))
    } else {
        bail!("choose one of --pty, --tcp-listen ADDR, --tcp-connect ADDR");
    })
}

/// The pose `t` seconds after the start: `speed * t` m along the heading from
/// the origin (`hs`, `hc`: sine and cosine of the heading).
fn truth_at(args: &Args, frame: &EnuFrame, hs: f64, hc: f64, t: f64) -> Result<Truth> {
    let d = args.speed * t;
    let lla = frame
        .lla_from_enu(&Enu {
            e: d * hs,
            n: d * hc,
            u: 0.0,
        })
        .map_err(|e| anyhow::anyhow!("pose: {e}"))?;
    Ok(Truth {
        lat_deg: lla.lat_deg(),
        lon_deg: lla.lon_deg(),
        height_m: lla.alt,
        heading_deg: args.heading,
        pitch_deg: args.pitch,
        vel_n_mps: args.speed * hc,
        vel_e_mps: args.speed * hs,
        vel_d_mps: 0.0,
    })
}

/// Streams one epoch per period until `--duration` or a termination request.
fn stream(
    args: &Args,
    emu: &mut RtkEmulator,
    events: &[(f64, Action)],
    frame: &EnuFrame,
    out: &mut Out,
) -> Result<()> {
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let period_ms = (period.as_millis() as u32).max(1);
    let t0 = gps_now(period_ms, 18);
    let start = Instant::now();
    let (hs, hc) = args.heading.to_radians().sin_cos();
    let mut buf = [0u8; MAX_EPOCH_BYTES + 32];
    let mut silent_until = 0.0f64;
    let mut clock_ms = args.clock_offset_ms;
    let mut next_event = 0;
    let mut k: u32 = 0;
    loop {
        let deadline = start + period * k;
        let now = Instant::now();
        // sleeps in slices of at most 100 ms, false once termination is requested
        if deadline > now && !fieldctl_app::signals::sleep(deadline - now) {
            break;
        }
        if fieldctl_app::signals::terminate_requested() {
            break;
        }
        let t = k as f64 * period.as_secs_f64();
        if args.duration.is_some_and(|d| t >= d) {
            break;
        }
        let mut glitch_ms = 0;
        while next_event < events.len() && events[next_event].0 <= t {
            match events[next_event].1 {
                Action::Quality(q) => emu.set_quality(q),
                Action::HeadingQuality(q) => emu.set_heading_quality(q),
                Action::Silent(s) => silent_until = t + s,
                Action::Clock(ms) => clock_ms = ms,
                Action::Glitch(ms) => glitch_ms = ms,
            }
            next_event += 1;
        }
        emu.set_dropout(if t < silent_until {
            Dropout::Silent
        } else {
            Dropout::None
        });
        let truth = truth_at(args, frame, hs, hc, t)?;
        let gt = t0
            .plus_ms(k.wrapping_mul(period_ms))
            .shifted_ms(clock_ms + glitch_ms);
        let mut start_at = 0;
        if args.noise_every.is_some_and(|n| n > 0 && k % n == n - 1) {
            buf[..16].copy_from_slice(b"\x00\xff\x13noise\x01\x02garbag");
            start_at = 16;
        }
        let mut n = emu.epoch(&truth, gt, &mut buf[start_at..])? + start_at;
        if n > start_at {
            if args.corrupt_every.is_some_and(|c| c > 0 && k % c == c - 1) {
                // Inside the first sentence's data: the checksum no longer matches.
                let i = start_at + 10;
                buf[i] = if buf[i] == b'7' { b'8' } else { b'7' };
            }
            if args.truncate_every.is_some_and(|c| c > 0 && k % c == c - 1) {
                n = start_at + (n - start_at) / 2;
            }
            out.send(&buf[..n]);
        }
        k = k.wrapping_add(1);
    }
    Ok(())
}
