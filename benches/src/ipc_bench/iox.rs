//! The iceoryx2 exchanges: the reference ping-pong (`iox-ref`), the hop (`iox-hop`)
//! and the bridge -> kernel -> bridge round trip (`iox-rt`), both sides busy-polling.

use std::path::Path;
use std::time::Duration;

use fieldctl_ipc::msg::{DriveCommand, Role, RtkSample};
use fieldctl_ipc::names::{Names, Topic};
use fieldctl_ipc::ports::{self, Publisher, Subscriber};
use fieldctl_ipc::time::monotonic_ns;
use iceoryx2::prelude::*;

use super::{
    BenchError, Ctx, Mode, ModeResult, STOP_SEQ, check_command, iox, kernel_command, measure, reap,
    rtk_sample, spawn_peer, unique_instance,
};

/// Busy-poll `sub` until a sample with `seq >= want` arrives (older ones are stale
/// duplicates from the handshake). Checks the clock only every 1024 polls.
pub(super) fn spin_receive<T: fieldctl_ipc::wire::Wire + core::fmt::Debug>(
    sub: &Subscriber<T>,
    seq_of: impl Fn(&T) -> u64,
    want: u64,
    deadline_ns: u64,
) -> Result<Option<T>, BenchError> {
    let mut polls: u32 = 0;
    loop {
        if let Some(s) = sub.receive().map_err(iox("receive"))? {
            let v = *s.payload();
            if seq_of(&v) >= want {
                return Ok(Some(v));
            }
            continue;
        }
        polls = polls.wrapping_add(1);
        if polls.is_multiple_of(1024) && monotonic_ns() > deadline_ns {
            return Ok(None);
        }
    }
}

pub(super) fn send<T: fieldctl_ipc::wire::Wire + core::fmt::Debug>(
    p: &Publisher<T>,
    v: T,
) -> Result<(), BenchError> {
    ports::send(p, v).map(|_| ()).map_err(iox("send"))
}

pub(super) fn run_iox_ref(ctx: &Ctx<'_>) -> Result<ModeResult, BenchError> {
    type S = ipc::Service;
    let instance = unique_instance();
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(iox("node"))?;
    let svc = |name: &str| {
        let n = ServiceName::new(&format!("{instance}/{name}")).map_err(iox("service name"))?;
        node.service_builder(&n)
            .publish_subscribe::<u64>()
            .max_publishers(1)
            .max_subscribers(1)
            .history_size(0)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .create()
            .map_err(iox("service"))
    };
    let a2b = svc("a2b")?;
    let b2a = svc("b2a")?;
    let timeout_ns = ctx.timeout_ns();
    let iterations = ctx.args.warmup + ctx.args.iterations;
    let barrier = std::sync::Barrier::new(2);
    let peer = ctx.peer;

    std::thread::scope(|sc| {
        let echo = sc.spawn(|| -> Result<Vec<String>, BenchError> {
            let notes = peer.apply();
            let tx = b2a.publisher_builder().create().map_err(iox("publisher"))?;
            let rx = a2b
                .subscriber_builder()
                .create()
                .map_err(iox("subscriber"))?;
            barrier.wait();
            for i in 0..iterations {
                let deadline = monotonic_ns() + timeout_ns;
                let mut polls = 0u32;
                loop {
                    if let Some(s) = rx.receive().map_err(iox("receive"))? {
                        let v = *s.payload();
                        drop(s);
                        tx.send_copy(v).map_err(iox("send"))?;
                        break;
                    }
                    polls = polls.wrapping_add(1);
                    if polls.is_multiple_of(1024) && monotonic_ns() > deadline {
                        return Err(BenchError::Timeout {
                            mode: "iox-ref peer",
                            iteration: i,
                            timeout: ctx.timeout,
                        });
                    }
                }
            }
            Ok(notes)
        });

        let mut notes = ctx.here.apply();
        let tx = a2b.publisher_builder().create().map_err(iox("publisher"))?;
        let rx = b2a
            .subscriber_builder()
            .create()
            .map_err(iox("subscriber"))?;
        barrier.wait();
        let r = measure(ctx, Mode::IoxRef, |seq| {
            tx.send_copy(seq).map_err(iox("send"))?;
            let deadline = monotonic_ns() + timeout_ns;
            let mut polls = 0u32;
            loop {
                if let Some(s) = rx.receive().map_err(iox("receive"))? {
                    return if *s.payload() == seq {
                        Ok(())
                    } else {
                        Err(BenchError::Mismatch {
                            mode: "iox-ref",
                            sent: seq,
                            got: *s.payload(),
                        })
                    };
                }
                polls = polls.wrapping_add(1);
                if polls.is_multiple_of(1024) && monotonic_ns() > deadline {
                    return Err(BenchError::Timeout {
                        mode: "iox-ref",
                        iteration: seq,
                        timeout: ctx.timeout,
                    });
                }
            }
        });
        let peer_notes = echo.join().map_err(|_| BenchError::Peer {
            mode: "iox-ref",
            detail: "echo thread panicked".into(),
        })??;
        let (hist, mean_ns) = r?;
        notes.extend(peer_notes.into_iter().map(|n| format!("peer: {n}")));
        Ok(ModeResult {
            mode: Mode::IoxRef,
            hist,
            mean_ns,
            notes,
        })
    })
}

/// The two topics of an iceoryx2 mode.
pub(super) struct IoxTopics {
    ping: Topic<RtkSample>,
    pong_rtk: Option<Topic<RtkSample>>,
    pong_cmd: Option<Topic<DriveCommand>>,
}

pub(super) fn iox_topics(names: &Names, mode: Mode) -> Result<IoxTopics, BenchError> {
    Ok(match mode {
        Mode::IoxHop => IoxTopics {
            ping: names.rtk("ping")?,
            pong_rtk: Some(names.rtk("pong")?),
            pong_cmd: None,
        },
        _ => IoxTopics {
            ping: names.rtk_tower(0),
            pong_rtk: None,
            pong_cmd: Some(names.drive_cmd("bus0")?),
        },
    })
}

pub(super) fn run_iox(ctx: &Ctx<'_>, mode: Mode) -> Result<ModeResult, BenchError> {
    let instance = unique_instance();
    let names = Names::for_instance(&instance)?;
    let topics = iox_topics(&names, mode)?;
    fieldctl_ipc::mac::install_generated().map_err(|e| BenchError::Peer {
        mode: mode.name(),
        detail: format!("run key: {e}"),
    })?;
    let node = ports::open_node(&names, Role::Bench, "bridge", SignalHandlingMode::Disabled)?;
    let tx = ports::publisher(&node, &topics.ping)?;
    let rx_rtk = topics
        .pong_rtk
        .as_ref()
        .map(|t| ports::subscriber(&node, t))
        .transpose()?;
    let rx_cmd = topics
        .pong_cmd
        .as_ref()
        .map(|t| ports::subscriber(&node, t))
        .transpose()?;
    let notes = ctx.here.apply();
    let child = spawn_peer(ctx, mode, &instance, Path::new(""))?;

    let result = (|| {
        // Handshake: ping seq 0 until the peer answers (its subscriber may connect
        // after our first send).
        let start = monotonic_ns();
        loop {
            send(&tx, rtk_sample(0))?;
            let deadline = monotonic_ns() + 20_000_000;
            let got = match (&rx_rtk, &rx_cmd) {
                (Some(r), _) => spin_receive(r, |s| s.seq, 0, deadline)?.is_some(),
                (_, Some(r)) => spin_receive(r, |c| c.seq, 0, deadline)?.is_some(),
                _ => unreachable!("one reply topic per mode"),
            };
            if got {
                break;
            }
            if monotonic_ns() - start > ctx.timeout_ns() {
                return Err(BenchError::Timeout {
                    mode: mode.name(),
                    iteration: 0,
                    timeout: ctx.timeout,
                });
            }
        }
        let timeout_ns = ctx.timeout_ns();
        let r = measure(ctx, mode, |seq| {
            let s = rtk_sample(seq);
            send(&tx, s)?;
            let deadline = monotonic_ns() + timeout_ns;
            let timeout = || BenchError::Timeout {
                mode: mode.name(),
                iteration: seq,
                timeout: ctx.timeout,
            };
            match (&rx_rtk, &rx_cmd) {
                (Some(r), _) => {
                    let back = spin_receive(r, |s| s.seq, seq, deadline)?.ok_or_else(timeout)?;
                    if back != s {
                        return Err(BenchError::Mismatch {
                            mode: mode.name(),
                            sent: seq,
                            got: back.seq,
                        });
                    }
                }
                (_, Some(r)) => {
                    let cmd = spin_receive(r, |c| c.seq, seq, deadline)?.ok_or_else(timeout)?;
                    check_command(&cmd, &s)?;
                }
                _ => unreachable!("one reply topic per mode"),
            }
            Ok(())
        });
        send(&tx, rtk_sample(STOP_SEQ))?;
        r
    })();
    if result.is_err() {
        // Best effort: make the peer exit before reaping it.
        let _ = send(&tx, rtk_sample(STOP_SEQ));
    }
    let reaped = reap(child, mode, ctx.timeout);
    let (hist, mean_ns) = result?;
    reaped?;
    Ok(ModeResult {
        mode,
        hist,
        mean_ns,
        notes,
    })
}

pub(super) fn child_iox(mode: Mode, instance: &str, timeout: Duration) -> Result<(), BenchError> {
    let names = Names::for_instance(instance)?;
    let topics = iox_topics(&names, mode)?;
    let node = ports::open_node(&names, Role::Bench, "kernel", SignalHandlingMode::Disabled)?;
    let rx = ports::subscriber(&node, &topics.ping)?;
    let tx_rtk = topics
        .pong_rtk
        .as_ref()
        .map(|t| ports::publisher(&node, t))
        .transpose()?;
    let tx_cmd = topics
        .pong_cmd
        .as_ref()
        .map(|t| ports::publisher(&node, t))
        .transpose()?;
    let timeout_ns = timeout.as_nanos() as u64;
    let mut n = 0;
    loop {
        let Some(s) = spin_receive(&rx, |s| s.seq, 0, monotonic_ns() + timeout_ns)? else {
            return Err(BenchError::Timeout {
                mode: mode.name(),
                iteration: n,
                timeout,
            });
        };
        if s.seq == STOP_SEQ {
            return Ok(());
        }
        match (&tx_rtk, &tx_cmd) {
            (Some(p), _) => send(p, s)?,
            (_, Some(p)) => send(p, kernel_command(&s))?,
            _ => unreachable!("one reply topic per mode"),
        }
        n += 1;
    }
}
