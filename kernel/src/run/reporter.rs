//! The non-RT reporter thread of the kernel: latency snapshots, the `.hlog` interval
//! log, the `.hgrm` on SIGUSR1 and at exit, and the frees the loop deferred. Times are
//! CLOCK_MONOTONIC ns.

use core::sync::atomic::{AtomicBool, Ordering};
use std::fs::File;
use std::io::Write;
use std::time::Duration;

use fieldctl_histio::hlog::{self as hlog_io, LogHeader, LogWriter};
use fieldctl_ipc::Names;
use fieldctl_ipc::msg::Role;
use fieldctl_ipc::ports;
use fieldctl_ipc::time::monotonic_ns;
use hdrhistogram::serialization::V2DeflateSerializer;
use iceoryx2::prelude::SignalHandlingMode;

use super::{Control, KERNEL_ID};
use crate::alloc;
use crate::config::KernelConfig;
use crate::hist::{self, HistSet};

/// The non-RT reporter: swaps intervals, publishes `LatencySnapshot`s, appends to the
/// `.hlog`, writes the `.hgrm` on request and at exit, and frees the system blocks the
/// loop deferred (`alloc::reclaim_deferred`, every 20 ms).
pub(super) fn reporter(
    cfg: &KernelConfig,
    names: &Names,
    mut rd: hist::ReaderSide<'_>,
    mut hlog: File,
    stop: &AtomicBool,
    ctl: &Control,
) {
    let publ = ports::open_node(
        names,
        Role::Kernel,
        "reporter",
        SignalHandlingMode::Disabled,
    )
    .and_then(|node| {
        let topic = names.latency(Role::Kernel, KERNEL_ID)?;
        ports::publisher(&node, &topic).map(|p| (node, p))
    });
    let publ = match publ {
        Ok(p) => Some(p),
        Err(e) => {
            tracing::error!("latency snapshots disabled: {e}");
            None
        }
    };
    let Ok(mut total) = HistSet::new(cfg.hist.highest_ns) else {
        return;
    };
    // The published snapshots are of the whole run (window from the first interval's
    // start), so `fieldctl latency` and the final report read as the run's figures.
    total.start_ns = 0;
    let mut serializer = V2DeflateSerializer::new();
    let start_wall = std::time::SystemTime::now();
    let start_mono = monotonic_ns();
    let header = LogHeader {
        comment: "fieldctl-kernel latency interval log, values in ns; tags: wake_lateness, step_compute, sample_age, sensor_to_actuator, stage_link, stage_bridge, stage_ipc_wait, stage_bus",
        start_time: Some(start_wall),
        max_value_divisor: 1.0,
    };
    let mut writer = match hlog_io::begin(&mut hlog, &mut serializer, &header) {
        Ok(w) => w,
        Err(e) => {
            tracing::error!("hlog: {e}");
            return;
        }
    };
    let counters = rd.counters();
    let tags = hist::TAGS;
    let mut seq = 0u64;
    let period = Duration::from_nanos(cfg.hist.snapshot_period_ns);
    let mut next = std::time::Instant::now() + period;
    let write_interval = |set: &HistSet, end_ns: u64, writer: &mut LogWriter<'_, '_, File>| {
        let rel = Duration::from_nanos(set.start_ns.saturating_sub(start_mono));
        let dur = Duration::from_nanos(end_ns.saturating_sub(set.start_ns));
        for (h, tag) in set.hists.iter().zip(tags) {
            if !h.is_empty() {
                let _ = hlog_io::write_interval(writer, tag, h.histogram(), rel, dur);
            }
        }
    };
    let write_hgrm = |total: &HistSet, counters: &hist::Counters| {
        let text = hist::hgrm_text(total, counters, cfg.period_ns);
        if let Err(e) = std::fs::write(&cfg.hist.hgrm, text) {
            tracing::error!("writing {}: {e}", cfg.hist.hgrm.display());
        }
    };
    loop {
        let stopping = stop.load(Ordering::Acquire);
        if stopping {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
        // System blocks the loop freed: the loop never calls `free` itself.
        alloc::reclaim_deferred();
        let dump = ctl.take_usr1();
        if std::time::Instant::now() < next && !dump {
            continue;
        }
        next = std::time::Instant::now() + period;
        if let Some((set, end)) = rd.take(Duration::from_secs(2)) {
            seq += 1;
            if total.start_ns == 0 {
                total.start_ns = set.start_ns;
            }
            total.add(set);
            let snap = hist::snapshot(&total, end, seq, counters);
            if let Some((_, p)) = &publ {
                let _ = ports::send(p, snap);
            }
            write_interval(set, end, &mut writer);
        }
        if dump {
            write_hgrm(&total, counters);
        }
    }
    // The loop has returned. An interval it flipped after a timed-out request is
    // collected first, then the one it was recording into is ours.
    if let Some((set, end)) = rd.take(Duration::ZERO) {
        total.add(set);
        write_interval(set, end, &mut writer);
    }
    // SAFETY: `stop` is set only after `run_loop` returned.
    let last = unsafe { rd.final_active() };
    let end = monotonic_ns();
    if total.start_ns == 0 {
        total.start_ns = last.start_ns;
    }
    total.add(last);
    seq += 1;
    if let Some((_, p)) = &publ {
        let _ = ports::send(p, hist::snapshot(&total, end, seq, counters));
    }
    write_interval(last, end, &mut writer);
    drop(writer);
    let _ = hlog.flush();
    write_hgrm(&total, counters);
    alloc::reclaim_deferred();
}
