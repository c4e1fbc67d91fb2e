//! SIGTERM/SIGINT request shutdown, SIGUSR1 requests a `.hgrm` dump. The handlers only
//! store to atomics (async-signal-safe); the loop and the reporter poll them.

use core::sync::atomic::{AtomicPtr, Ordering};

use super::run::Control;

static CONTROL: AtomicPtr<Control> = AtomicPtr::new(core::ptr::null_mut());

extern "C" fn on_signal(sig: libc::c_int) {
    let c = CONTROL.load(Ordering::Acquire);
    if c.is_null() {
        return;
    }
    // SAFETY: `install` stores a pointer to a `'static` Control.
    let c = unsafe { &*c };
    if sig == libc::SIGUSR1 {
        c.dump.store(true, Ordering::Release);
    } else {
        c.shutdown.store(true, Ordering::Release);
    }
}

/// Route SIGTERM, SIGINT and SIGUSR1 to `control`.
pub fn install(control: &'static Control) -> std::io::Result<()> {
    CONTROL.store(control as *const Control as *mut Control, Ordering::Release);
    for sig in [libc::SIGTERM, libc::SIGINT, libc::SIGUSR1] {
        // SAFETY: a zeroed sigaction with a plain handler is valid; the handler only
        // touches atomics.
        unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = libc::SA_RESTART;
            if libc::sigaction(sig, &sa, core::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
    }
    Ok(())
}
