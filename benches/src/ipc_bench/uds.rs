//! The Unix-domain-socket baseline (`uds-hop`, `uds-rt`): the same messages as plain
//! bytes over a `SOCK_STREAM` socket, blocking reads.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::time::{Duration, Instant};

use fieldctl_ipc::msg::{DriveCommand, DriveSetpoint, MAX_DRIVES, RtkSample};

use super::{
    BenchError, Ctx, Mode, ModeResult, STOP_SEQ, check_command, io, kernel_command, measure, reap,
    rtk_sample, spawn_peer,
};

/// Messages copied byte for byte over the Unix socket.
///
/// # Safety
/// Implementors are `#[repr(C)]`, have no padding bytes, and every bit pattern is a
/// valid value (integers and floats only).
pub(super) unsafe trait Plain: Copy {
    fn seq(&self) -> u64;
}

// SAFETY: repr(C) u64/f64/f32/u8 fields with explicit reserved bytes, 72 bytes, no
// padding (checked below); any bits are valid.
unsafe impl Plain for RtkSample {
    fn seq(&self) -> u64 {
        self.seq
    }
}

// SAFETY: repr(C), 32-byte header + 16 x 16-byte setpoints, no padding (checked
// below); integers and floats only.
unsafe impl Plain for DriveCommand {
    fn seq(&self) -> u64 {
        self.seq
    }
}

const _: () = assert!(core::mem::size_of::<RtkSample>() == 88);
const _: () = assert!(core::mem::size_of::<DriveSetpoint>() == 16);
const _: () = assert!(core::mem::size_of::<DriveCommand>() == 32 + 16 * MAX_DRIVES);

pub(super) fn bytes_of<T: Plain>(v: &T) -> &[u8] {
    // SAFETY: `Plain` types have no padding, so all size_of::<T>() bytes are
    // initialised.
    unsafe { core::slice::from_raw_parts((v as *const T).cast::<u8>(), size_of::<T>()) }
}

pub(super) fn read_plain<T: Plain>(s: &mut UnixStream, buf: &mut [u8]) -> std::io::Result<T> {
    let buf = &mut buf[..size_of::<T>()];
    s.read_exact(buf)?;
    // SAFETY: `buf` holds size_of::<T>() bytes and any bit pattern is a valid `T`.
    Ok(unsafe { core::ptr::read_unaligned(buf.as_ptr().cast::<T>()) })
}

pub(super) fn run_uds(ctx: &Ctx<'_>, mode: Mode) -> Result<ModeResult, BenchError> {
    let dir = tempfile::tempdir().map_err(io("creating the socket directory"))?;
    let path = dir.path().join("bench.sock");
    let listener = UnixListener::bind(&path).map_err(io("binding the unix socket"))?;
    listener
        .set_nonblocking(true)
        .map_err(io("configuring the unix socket"))?;
    let notes = ctx.here.apply();
    let child = spawn_peer(ctx, mode, "", &path)?;

    let result = (|| {
        let end = Instant::now() + ctx.timeout;
        let mut s = loop {
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if Instant::now() > end {
                        return Err(BenchError::Timeout {
                            mode: mode.name(),
                            iteration: 0,
                            timeout: ctx.timeout,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => return Err(io("accepting the peer")(e)),
            }
        };
        s.set_nonblocking(false)
            .map_err(io("configuring the stream"))?;
        s.set_read_timeout(Some(ctx.timeout))
            .map_err(io("configuring the stream"))?;
        let mut buf = [0u8; size_of::<DriveCommand>()];
        let r = measure(ctx, mode, |seq| {
            let sample = rtk_sample(seq);
            s.write_all(bytes_of(&sample))
                .map_err(io("writing to the peer"))?;
            if mode == Mode::UdsHop {
                let back: RtkSample =
                    read_plain(&mut s, &mut buf).map_err(io("reading from the peer"))?;
                if back != sample {
                    return Err(BenchError::Mismatch {
                        mode: mode.name(),
                        sent: seq,
                        got: back.seq,
                    });
                }
            } else {
                let cmd: DriveCommand =
                    read_plain(&mut s, &mut buf).map_err(io("reading from the peer"))?;
                check_command(&cmd, &sample)?;
            }
            Ok(())
        });
        let _ = s.write_all(bytes_of(&rtk_sample(STOP_SEQ)));
        r
    })();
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

pub(super) fn child_uds(mode: Mode, path: &Path, timeout: Duration) -> Result<(), BenchError> {
    let mut s = UnixStream::connect(path).map_err(io("connecting to the bench"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(io("configuring the stream"))?;
    let mut buf = [0u8; size_of::<RtkSample>()];
    loop {
        let sample: RtkSample = read_plain(&mut s, &mut buf).map_err(io("reading a sample"))?;
        if sample.seq() == STOP_SEQ {
            return Ok(());
        }
        if mode == Mode::UdsHop {
            s.write_all(bytes_of(&sample))
        } else {
            s.write_all(bytes_of(&kernel_command(&sample)))
        }
        .map_err(io("writing the reply"))?;
    }
}
