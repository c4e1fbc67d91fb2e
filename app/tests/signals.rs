//! The latch against iceoryx2 in one process: our handler stays in place however
//! iceoryx2 is used, a SIGTERM followed at once by SIGCONT (as `timeout(1)` sends them)
//! is not lost, and the dispositions iceoryx2 would have changed are left as they were.
//! One test function: signal dispositions are per process.

use std::time::Duration;

use fieldctl_app::signals;
use fieldctl_ipc::{Names, Role, ports};
use iceoryx2::prelude::SignalHandlingMode;

fn handler_of(sig: libc::c_int) -> usize {
    // SAFETY: query only; a zeroed sigaction is a valid out-parameter.
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        assert_eq!(libc::sigaction(sig, std::ptr::null(), &mut old), 0);
        old.sa_sigaction
    }
}

#[test]
fn latch_survives_iceoryx2_and_sigcont() {
    fieldctl_ipc::mac::install_generated().unwrap();
    // started with SIGTERM blocked (as a parent may leave it): install unblocks it
    // SAFETY: plain sigprocmask calls on this thread with an initialised set.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGTERM);
        assert_eq!(
            libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()),
            0
        );
    }
    let latch = signals::install().unwrap();
    // SAFETY: query only.
    unsafe {
        let mut cur: libc::sigset_t = std::mem::zeroed();
        assert_eq!(
            libc::pthread_sigmask(libc::SIG_BLOCK, std::ptr::null(), &mut cur),
            0
        );
        assert_eq!(
            libc::sigismember(&cur, libc::SIGTERM),
            0,
            "SIGTERM unblocked"
        );
    }
    signals::check().unwrap();
    assert_eq!(
        handler_of(libc::SIGQUIT),
        libc::SIG_DFL,
        "SIGQUIT left alone"
    );
    assert_eq!(
        handler_of(libc::SIGTSTP),
        libc::SIG_DFL,
        "SIGTSTP left alone"
    );

    let names = Names::for_instance(&format!("appsig-{}", std::process::id())).unwrap();
    // Even a node that asks iceoryx2 to handle termination does not displace ours.
    let node = ports::open_node(
        &names,
        Role::Bench,
        "a",
        SignalHandlingMode::HandleTerminationRequests,
    )
    .unwrap();
    let _hb: ports::Publisher<fieldctl_ipc::Heartbeat> =
        ports::publisher(&node, &names.heartbeat(Role::Bench, "a").unwrap()).unwrap();
    assert!(node.wait(Duration::ZERO).is_ok());
    signals::check().unwrap();

    assert!(!latch.terminate_requested());
    // SAFETY: raise(3) on this process; our handler only stores atomics.
    unsafe {
        libc::raise(libc::SIGUSR1);
        libc::raise(libc::SIGTERM);
        libc::raise(libc::SIGCONT);
    }
    // iceoryx2 reading (and resetting) its own flag takes nothing from ours
    let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    let _ = node.wait(Duration::ZERO);
    assert!(latch.terminate_requested());
    assert!(signals::terminate_requested());
    assert_eq!(latch.terminated_by(), Some(libc::SIGTERM));
    assert!(signals::handover_requested());
    assert!(
        !signals::sleep(Duration::from_secs(5)),
        "sleep returns at once"
    );
    signals::check().unwrap();
}
