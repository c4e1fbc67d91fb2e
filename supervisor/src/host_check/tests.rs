use super::clock::*;
use super::ipc::*;
use super::kernel::*;
use super::limits::*;
use super::*;

const LIMITS_DEFAULT: &str = "\
Limit                     Soft Limit           Hard Limit           Units     
Max cpu time              unlimited            unlimited            seconds   
Max locked memory         8388608              8388608              bytes     
Max nice priority         0                    0                    
Max realtime priority     0                    0                    
Max realtime timeout      unlimited            unlimited            us        
";

const LIMITS_SERVICE: &str = "\
Limit                     Soft Limit           Hard Limit           Units     
Max locked memory         unlimited            unlimited            bytes     
Max realtime priority     90                   90                   
";

#[test]
fn preempt_rt_version_strings() {
    assert!(is_preempt_rt(
        "#1 SMP PREEMPT_RT Debian 6.1.158-1 (2025-11-09)"
    ));
    assert!(is_preempt_rt(
        "#1 SMP PREEMPT RT Fri Jan 1 00:00:00 UTC 2021"
    ));
    assert!(!is_preempt_rt(
        "#1 SMP PREEMPT_DYNAMIC Debian 6.1.158-1 (2025-11-09)"
    ));
    assert!(!is_preempt_rt("#1 SMP PREEMPT Debian 6.1.158-1"));
    assert!(!is_preempt_rt(""));
    assert_eq!(parse_realtime_flag("1\n"), Some(true));
    assert_eq!(parse_realtime_flag("0"), Some(false));
    assert_eq!(parse_realtime_flag("yes"), None);
}

#[test]
fn cpu_lists() {
    assert_eq!(parse_cpu_list("\n"), Ok(vec![]));
    assert_eq!(parse_cpu_list("3\n"), Ok(vec![3]));
    assert_eq!(parse_cpu_list("2-3,6"), Ok(vec![2, 3, 6]));
    assert_eq!(parse_cpu_list("0-7:2/4"), Ok(vec![0, 1, 4, 5]));
    assert_eq!(parse_cpu_list("5,1-2,2"), Ok(vec![1, 2, 5]));
    assert!(matches!(
        parse_cpu_list("3-1"),
        Err(CpuListError::BadRange(_))
    ));
    assert!(matches!(
        parse_cpu_list("a"),
        Err(CpuListError::BadNumber(_))
    ));
    assert!(matches!(
        parse_cpu_list("0-7:3/2"),
        Err(CpuListError::BadRange(_))
    ));
}

#[test]
fn proc_limits_rows() {
    let d = parse_proc_limits(LIMITS_DEFAULT);
    assert_eq!(
        d.rtprio,
        Some(Limit {
            soft: Some(0),
            hard: Some(0)
        })
    );
    assert_eq!(
        d.memlock,
        Some(Limit {
            soft: Some(8 << 20),
            hard: Some(8 << 20)
        })
    );
    let s = parse_proc_limits(LIMITS_SERVICE);
    assert_eq!(
        s.rtprio,
        Some(Limit {
            soft: Some(90),
            hard: Some(90)
        })
    );
    assert_eq!(
        s.memlock,
        Some(Limit {
            soft: None,
            hard: None
        })
    );
    assert_eq!(parse_proc_limits("garbage"), ProcLimits::default());
}

#[test]
fn cap_eff_bits() {
    let st = "Name:\tx\nCapInh:\t0000000000000000\nCapEff:\t0000000000800000\n";
    let c = parse_cap_eff(st);
    assert_eq!(c, Some(1 << CAP_SYS_NICE));
    assert!(has_cap(c, CAP_SYS_NICE));
    assert!(!has_cap(c, CAP_IPC_LOCK));
    assert_eq!(parse_cap_eff("Name: x\n"), None);
}

#[test]
fn rtprio_evaluation() {
    let zero = Some(Limit {
        soft: Some(0),
        hard: Some(0),
    });
    assert_eq!(evaluate_rtprio(zero, Some(0), 80).status, Status::Warn);
    assert!(evaluate_rtprio(zero, Some(0), 80).fix.is_some());
    let ninety = Some(Limit {
        soft: Some(90),
        hard: Some(90),
    });
    assert_eq!(evaluate_rtprio(ninety, Some(0), 80).status, Status::Ok);
    assert_eq!(evaluate_rtprio(ninety, Some(0), 95).status, Status::Warn);
    let soft_low = Some(Limit {
        soft: Some(0),
        hard: Some(99),
    });
    let f = evaluate_rtprio(soft_low, Some(0), 80);
    assert_eq!(f.status, Status::Warn);
    assert!(f.detail.contains("soft limit"), "{}", f.detail);
    // CAP_SYS_NICE overrides a zero limit
    assert_eq!(
        evaluate_rtprio(zero, Some(1 << CAP_SYS_NICE), 80).status,
        Status::Ok
    );
    // but CAP_IPC_LOCK does not
    assert_eq!(
        evaluate_rtprio(zero, Some(1 << CAP_IPC_LOCK), 80).status,
        Status::Warn
    );
}

#[test]
fn memlock_evaluation() {
    let eight = Some(Limit {
        soft: Some(8 << 20),
        hard: Some(8 << 20),
    });
    assert_eq!(
        evaluate_memlock(eight, Some(0), 256 << 20).status,
        Status::Warn
    );
    assert_eq!(evaluate_memlock(eight, Some(0), 4 << 20).status, Status::Ok);
    let inf = Some(Limit {
        soft: None,
        hard: None,
    });
    assert_eq!(evaluate_memlock(inf, Some(0), 256 << 20).status, Status::Ok);
    assert_eq!(
        evaluate_memlock(eight, Some(1 << CAP_IPC_LOCK), 256 << 20).status,
        Status::Ok
    );
    assert_eq!(
        evaluate_memlock(eight, Some(1 << CAP_SYS_NICE), 256 << 20).status,
        Status::Warn
    );
}

#[test]
fn remove_ipc_file_parsing() {
    let debian_default = "[Login]\n#NAutoVTs=6\n#RemoveIPC=yes\n";
    assert_eq!(parse_remove_ipc(debian_default), None);
    assert_eq!(parse_remove_ipc("[Login]\nRemoveIPC=no\n"), Some(false));
    assert_eq!(
        parse_remove_ipc("[Login]\nRemoveIPC = yes\nRemoveIPC=false\n"),
        Some(false)
    );
    // a key outside [Login] does not count
    assert_eq!(parse_remove_ipc("[Other]\nRemoveIPC=no\n"), None);
    assert_eq!(parse_remove_ipc("[Login]\nRemoveIPC=maybe\n"), None);
}

fn write(root: &Path, rel: &str, contents: &str) {
    let p = root.join(rel);
    fs::create_dir_all(p.parent().unwrap()).unwrap();
    fs::write(p, contents).unwrap();
}

#[test]
fn remove_ipc_dropin_order() {
    let t = tempfile::tempdir().unwrap();
    let r = t.path();
    // default: yes
    assert_eq!(
        effective_remove_ipc(r),
        RemoveIpc {
            enabled: true,
            source: None
        }
    );
    assert_eq!(check_remove_ipc(r).status, Status::Warn);
    write(r, "etc/systemd/logind.conf", "[Login]\n#RemoveIPC=yes\n");
    write(
        r,
        "usr/lib/systemd/logind.conf.d/50-vendor.conf",
        "[Login]\nRemoveIPC=no\n",
    );
    assert!(!effective_remove_ipc(r).enabled);
    // a later file name wins
    write(
        r,
        "etc/systemd/logind.conf.d/90-site.conf",
        "[Login]\nRemoveIPC=yes\n",
    );
    assert!(effective_remove_ipc(r).enabled);
    // a same-named file in /etc masks the vendor's
    write(
        r,
        "etc/systemd/logind.conf.d/50-vendor.conf",
        "[Login]\nRemoveIPC=yes\n",
    );
    write(r, "etc/systemd/logind.conf.d/90-site.conf", "[Login]\n");
    let e = effective_remove_ipc(r);
    assert!(e.enabled);
    assert!(
        e.source
            .unwrap()
            .ends_with("etc/systemd/logind.conf.d/50-vendor.conf")
    );
    write(
        r,
        "etc/systemd/logind.conf.d/fieldctl.conf",
        "[Login]\nRemoveIPC=no\n",
    );
    let f = check_remove_ipc(r);
    assert_eq!(f.status, Status::Ok);
    assert!(
        f.detail
            .contains("/etc/systemd/logind.conf.d/fieldctl.conf"),
        "{}",
        f.detail
    );
}

#[test]
fn preempt_rt_check_on_trees() {
    let t = tempfile::tempdir().unwrap();
    let r = t.path();
    write(
        r,
        "proc/sys/kernel/version",
        "#1 SMP PREEMPT_DYNAMIC Debian 6.1.158-1\n",
    );
    assert_eq!(check_preempt_rt(r).status, Status::Warn);
    write(r, "sys/kernel/realtime", "1\n");
    assert_eq!(check_preempt_rt(r).status, Status::Ok);
}

#[test]
fn governor_and_isolation_on_trees() {
    let t = tempfile::tempdir().unwrap();
    let r = t.path();
    let cpu = "sys/devices/system/cpu";
    // no cpufreq at all: fixed frequency or VM
    fs::create_dir_all(r.join(cpu).join("cpu0")).unwrap();
    assert_eq!(check_governor(r).status, Status::Ok);
    write(
        r,
        &format!("{cpu}/cpu0/cpufreq/scaling_governor"),
        "performance\n",
    );
    write(
        r,
        &format!("{cpu}/cpu1/cpufreq/scaling_governor"),
        "powersave\n",
    );
    write(
        r,
        &format!("{cpu}/cpufreq/policy0/scaling_governor"),
        "powersave\n",
    );
    let g = check_governor(r);
    assert_eq!(g.status, Status::Warn);
    assert_eq!(g.detail, "not performance: cpu1=powersave");
    write(
        r,
        &format!("{cpu}/cpu1/cpufreq/scaling_governor"),
        "performance\n",
    );
    assert_eq!(check_governor(r).status, Status::Ok);

    assert_eq!(check_isolated(r, &[]).status, Status::Warn); // file absent
    write(r, &format!("{cpu}/isolated"), "\n");
    assert_eq!(check_isolated(r, &[]).status, Status::Warn);
    write(r, &format!("{cpu}/isolated"), "2-3\n");
    assert_eq!(check_isolated(r, &[3]).status, Status::Ok);
    let w = check_isolated(r, &[1, 3]);
    assert_eq!(w.status, Status::Warn);
    assert!(w.detail.ends_with("pinned to 1"), "{}", w.detail);
}

#[test]
fn iceoryx2_root_on_trees() {
    use std::os::unix::fs::PermissionsExt;
    let t = tempfile::tempdir().unwrap();
    let r = t.path();
    fs::create_dir_all(r.join("tmp")).unwrap();
    let f = check_iceoryx2_root(r);
    assert_eq!(f.status, Status::Ok);
    assert!(
        f.detail.contains("/tmp/iceoryx2/ (default) absent"),
        "{}",
        f.detail
    );

    assert_eq!(
        parse_iceoryx2_root_path("[global]\nroot-path = '/run/iox2/'\nprefix = 'iox2_'\n"),
        Some("/run/iox2/".to_string())
    );
    assert_eq!(parse_iceoryx2_root_path("[defaults]\n"), None);
    assert_eq!(parse_iceoryx2_root_path("not toml ["), None);

    write(
        r,
        "etc/iceoryx2/iceoryx2.toml",
        "[global]\nroot-path = '/run/iox2/'\n",
    );
    fs::create_dir_all(r.join("run/iox2")).unwrap();
    fs::set_permissions(r.join("run/iox2"), fs::Permissions::from_mode(0o777)).unwrap();
    let f = check_iceoryx2_root(r);
    assert_eq!(f.status, Status::Warn);
    assert!(
        f.detail
            .contains("/run/iox2/ (/etc/iceoryx2/iceoryx2.toml) mode 0777"),
        "{}",
        f.detail
    );
    fs::set_permissions(r.join("run/iox2"), fs::Permissions::from_mode(0o1777)).unwrap();
    assert_eq!(check_iceoryx2_root(r).status, Status::Ok);
    fs::set_permissions(r.join("run/iox2"), fs::Permissions::from_mode(0o770)).unwrap();
    assert_eq!(check_iceoryx2_root(r).status, Status::Ok);

    write(
        r,
        "etc/iceoryx2/iceoryx2.toml",
        "[global]\nroot-path = '/run/file'\n",
    );
    write(r, "run/file", "");
    assert_eq!(check_iceoryx2_root(r).status, Status::Warn);
}

#[test]
fn run_with_pid_reads_its_limits_and_renders() {
    let t = tempfile::tempdir().unwrap();
    let r = t.path();
    write(r, "proc/4242/limits", LIMITS_SERVICE);
    write(r, "proc/4242/status", "CapEff:\t0000000000000000\n");
    let opts = Options {
        root: r.to_path_buf(),
        pid: Some(4242),
        ..Options::default()
    };
    let f = run(&opts);
    assert_eq!(f.len(), 7);
    let rt = f.iter().find(|f| f.check == "rtprio").unwrap();
    assert_eq!(rt.status, Status::Ok, "{rt:?}");
    assert!(rt.detail.contains("soft 90 hard 90") && rt.detail.contains("pid 4242"));
    let ml = f.iter().find(|f| f.check == "memlock").unwrap();
    assert_eq!(ml.status, Status::Ok);
    write(r, "proc/4242/limits", LIMITS_DEFAULT);
    let f = run(&opts);
    let text = render(&f);
    assert!(text.contains("warn  rtprio"), "{text}");
    assert!(text.contains("fix: run as the fieldctl service"), "{text}");
    let warns = f.iter().filter(|f| f.status == Status::Warn).count();
    assert!(text.ends_with(&format!("{} ok, {warns} warn, 0 fail\n", 7 - warns)));
    assert_eq!(exit_status(&f, false), 0);
    assert_eq!(exit_status(&f, true), i32::from(warns > 0));
}

fn synced() -> KernelClock {
    KernelClock {
        state: timex::TIME_OK,
        status: timex::STA_PLL | timex::STA_NANO,
        offset_ns: -12_000,
        maxerror_us: 1_500,
        esterror_us: 20,
        freq_ppm: -6.25,
        pps_jitter_ns: 0,
        pps_counts: [0; 4],
    }
}

#[test]
fn clock_limits_follow_the_budget() {
    let l = ClockLimits::for_budget(440.0);
    assert!((l.warn_ms - 10.0).abs() < 1e-9 && (l.fail_ms - 44.0).abs() < 1e-9);
    assert_eq!(l.grade(0.5), Status::Ok);
    assert_eq!(l.grade(10.0), Status::Ok);
    assert_eq!(l.grade(10.1), Status::Warn);
    assert_eq!(l.grade(44.1), Status::Fail);
    assert_eq!(l.grade(f64::NAN), Status::Fail);
    let k5 = ClockLimits::for_budget(88.0);
    assert_eq!(k5.grade(8.9), Status::Fail);
}

#[test]
fn kernel_clock_synced_is_ok_with_thresholds_shown() {
    let lim = ClockLimits::for_budget(440.0);
    let f = evaluate_kernel_clock(&synced(), &lim);
    assert_eq!(f.status, Status::Ok, "{f:?}");
    assert_eq!(f.check, "clock-sync");
    assert!(
        f.detail.starts_with("synchronised; max error 1.5 ms"),
        "{}",
        f.detail
    );
    assert!(f.detail.contains("offset -0.012 ms"), "{}", f.detail);
    assert!(
        f.detail
            .ends_with("warn > 10.0 ms, fail > 44.0 ms of the 440 ms budget (the rtk-bridge's clock tolerance, [clock] max_lead_ms)"),
        "{}",
        f.detail
    );
    assert!(!f.detail.contains("PPS"), "{}", f.detail);
    assert!(f.fix.is_none());
}

#[test]
fn kernel_clock_unsynced_fails() {
    let lim = ClockLimits::for_budget(440.0);
    // what a host without a time daemon reports: 16 s max error, TIME_ERROR
    let k = KernelClock {
        state: timex::TIME_ERROR,
        status: timex::STA_UNSYNC,
        maxerror_us: 16_000_000,
        esterror_us: 16_000_000,
        ..synced()
    };
    let f = evaluate_kernel_clock(&k, &lim);
    assert_eq!(f.status, Status::Fail);
    assert!(
        f.detail.starts_with("NOT synchronised (STA_UNSYNC)"),
        "{}",
        f.detail
    );
    assert!(f.fix.as_deref().unwrap().contains("chrony"));
    // unsynchronised fails even with a small (stale) error figure
    let k = KernelClock {
        status: timex::STA_UNSYNC,
        ..synced()
    };
    assert_eq!(evaluate_kernel_clock(&k, &lim).status, Status::Fail);
}

#[test]
fn kernel_clock_large_error_warns_then_fails() {
    let lim = ClockLimits::for_budget(440.0);
    let warn = KernelClock {
        maxerror_us: 12_000,
        ..synced()
    };
    assert_eq!(evaluate_kernel_clock(&warn, &lim).status, Status::Warn);
    let fail = KernelClock {
        maxerror_us: 45_000,
        ..synced()
    };
    assert_eq!(evaluate_kernel_clock(&fail, &lim).status, Status::Fail);
    // the offset still to be slewed counts on top of the max error
    let off = KernelClock {
        maxerror_us: 8_000,
        offset_ns: -3_000_000,
        ..synced()
    };
    assert_eq!(evaluate_kernel_clock(&off, &lim).status, Status::Warn);
    // a tighter budget (K = 5: 88 ms) tightens the limits
    let tight = ClockLimits::for_budget(88.0);
    assert_eq!(evaluate_kernel_clock(&synced(), &tight).status, Status::Ok);
    let f = evaluate_kernel_clock(&warn, &tight);
    assert_eq!(f.status, Status::Fail);
    assert!(
        f.detail.contains("fail > 8.8 ms of the 88 ms budget"),
        "{}",
        f.detail
    );
}

#[test]
fn kernel_clock_pps_and_leap() {
    let lim = ClockLimits::for_budget(440.0);
    let pps = KernelClock {
        status: timex::STA_PLL
            | timex::STA_PPSFREQ
            | timex::STA_PPSTIME
            | timex::STA_PPSSIGNAL
            | timex::STA_NANO,
        maxerror_us: 30,
        esterror_us: 1,
        pps_jitter_ns: 850,
        pps_counts: [12, 0, 1, 0],
        ..synced()
    };
    let f = evaluate_kernel_clock(&pps, &lim);
    assert_eq!(f.status, Status::Ok, "{f:?}");
    assert!(
        f.detail.contains(
            "kernel PPS: PPSSIGNAL|PPSFREQ|PPSTIME, jitter 0.001 ms, cal/err/jit/stb 12/0/1/0"
        ),
        "{}",
        f.detail
    );
    // PPS discipline asked for but the signal is gone: TIME_ERROR
    let lost = KernelClock {
        state: timex::TIME_ERROR,
        status: timex::STA_PLL | timex::STA_PPSTIME | timex::STA_NANO,
        ..pps
    };
    let f = evaluate_kernel_clock(&lost, &lim);
    assert_eq!(f.status, Status::Warn);
    assert!(f.detail.contains("TIME_ERROR"), "{}", f.detail);
    // a leap second announced
    let leap = KernelClock {
        state: timex::TIME_INS,
        status: timex::STA_PLL | timex::STA_INS,
        ..synced()
    };
    let f = evaluate_kernel_clock(&leap, &lim);
    assert_eq!(f.status, Status::Warn);
    assert!(
        f.detail.contains("leap second insertion pending"),
        "{}",
        f.detail
    );
    let oop = KernelClock {
        state: timex::TIME_OOP,
        ..synced()
    };
    assert_eq!(evaluate_kernel_clock(&oop, &lim).status, Status::Warn);
}

#[test]
fn kernel_clock_from_a_captured_timex() {
    // SAFETY: all-zero is a valid timex
    let mut tx: libc::timex = unsafe { std::mem::zeroed() };
    tx.status = timex::STA_PLL; // microsecond units
    tx.offset = -250; // µs
    tx.maxerror = 2_000;
    tx.esterror = 40;
    tx.freq = -409_600; // -6.25 ppm in 16.16
    tx.jitter = 3;
    tx.calcnt = 4;
    let k = KernelClock::from_timex(timex::TIME_OK, &tx);
    assert_eq!(k.offset_ns, -250_000);
    assert_eq!(k.pps_jitter_ns, 3_000);
    assert_eq!(k.maxerror_us, 2_000);
    assert!((k.freq_ppm + 6.25).abs() < 1e-9);
    assert!((k.error_ms() - 2.25).abs() < 1e-9);
    assert_eq!(k.pps_counts, [4, 0, 0, 0]);
    tx.status |= timex::STA_NANO;
    tx.offset = -250;
    let k = KernelClock::from_timex(timex::TIME_OK, &tx);
    assert_eq!(k.offset_ns, -250);
    // the live read works unprivileged (modes = 0)
    let live = read_kernel_clock().expect("adjtimex");
    assert!((timex::TIME_OK..=timex::TIME_ERROR).contains(&live.state));
}

// `chronyc -c tracking` lines in chrony's CSV format
const CHRONY_PPS: &str = "50505300,PPS,1,1717171717.123456789,-0.000000412,-0.000000380,0.000000950,-6.262,-0.001,0.021,0.000000001,0.000011047,16.0,Normal\n";
const CHRONY_NMEA: &str = "4E4D4541,NMEA,1,1717171717.000000000,0.006500000,0.004100000,0.004800000,-6.262,0.010,0.350,0.000000001,0.001500000,16.0,Normal\n";
const CHRONY_NTP: &str = "A29FC87B,162.159.200.123,3,1588789023.380350540,0.000064372,0.000019315,0.000131244,-6.262,-0.001,0.021,0.015039681,0.000811047,1031.0,Normal\n";
const CHRONY_UNSYNC: &str = "00000000,,0,0.000000000,0.000000000,0.000000000,0.000000000,0.000,0.000,0.000,1.000000000,1.000000000,0.0,Not synchronised\n";

#[test]
fn chrony_tracking_csv_parses() {
    let t = parse_chrony_tracking(CHRONY_NTP).unwrap();
    assert_eq!(t.ref_id, 0xA29F_C87B);
    assert_eq!(t.name, "162.159.200.123");
    assert_eq!(t.stratum, 3);
    assert!((t.ref_time_s - 1_588_789_023.380_350_5).abs() < 1e-3);
    assert!((t.system_offset_s - 64.372e-6).abs() < 1e-12);
    assert!((t.last_offset_s - 19.315e-6).abs() < 1e-12);
    assert!((t.rms_offset_s - 131.244e-6).abs() < 1e-12);
    assert!((t.freq_ppm + 6.262).abs() < 1e-9);
    assert!((t.root_delay_s - 0.015_039_681).abs() < 1e-12);
    assert!((t.update_interval_s - 1031.0).abs() < 1e-9);
    assert_eq!(t.leap, ChronyLeap::Normal);

    let u = parse_chrony_tracking(CHRONY_UNSYNC).unwrap();
    assert_eq!((u.ref_id, u.name.as_str(), u.stratum), (0, "", 0));
    assert_eq!(u.leap, ChronyLeap::NotSynchronised);
    // CRLF, leading blank line, spaces, other leap spellings
    let p = parse_chrony_tracking(&format!(
        "\n{}",
        CHRONY_PPS.replace(",Normal\n", ", Insert second\r\n")
    ))
    .unwrap();
    assert_eq!(p.name, "PPS");
    assert_eq!(p.leap, ChronyLeap::InsertSecond);
    let d = parse_chrony_tracking(&CHRONY_PPS.replace("Normal", "Delete second")).unwrap();
    assert_eq!(d.leap, ChronyLeap::DeleteSecond);
    // a name with a comma in it
    let c = parse_chrony_tracking(&CHRONY_NMEA.replace(",NMEA,", ",GPS,A,")).unwrap();
    assert_eq!(c.name, "GPS,A");
    assert_eq!(c.stratum, 1);
    // refused
    assert!(parse_chrony_tracking("").is_err());
    assert!(parse_chrony_tracking("506 Cannot talk to daemon\n").is_err());
    assert!(parse_chrony_tracking(&CHRONY_NTP.replace("A29FC87B", "xyz")).is_err());
    let e = parse_chrony_tracking(&CHRONY_NTP.replace(",3,", ",three,")).unwrap_err();
    assert!(e.contains("stratum"), "{e}");
    let e = parse_chrony_tracking(&CHRONY_NTP.replace("0.000131244", "n/a")).unwrap_err();
    assert!(e.contains("RMS offset"), "{e}");
}

#[test]
fn chrony_tracking_evaluation() {
    let lim = ClockLimits::for_budget(440.0);
    let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_PPS).unwrap(), &lim);
    assert_eq!(f.status, Status::Ok, "{f:?}");
    assert!(
        f.detail
            .starts_with("reference PPS stratum 1, system offset -0.000 ms"),
        "{}",
        f.detail
    );
    // NMEA only: 6.5 + 4.8 ms = 11.3 ms > 10 ms
    let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_NMEA).unwrap(), &lim);
    assert_eq!(f.status, Status::Warn, "{f:?}");
    assert!(f.detail.contains("|offset| + RMS 11.3 ms"), "{}", f.detail);
    let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_NTP).unwrap(), &lim);
    assert_eq!(f.status, Status::Ok, "{f:?}");
    assert!(
        f.detail.contains("not a local GNSS refclock"),
        "{}",
        f.detail
    );
    let f = evaluate_chrony(&parse_chrony_tracking(CHRONY_UNSYNC).unwrap(), &lim);
    assert_eq!(f.status, Status::Warn);
    assert!(f.detail.contains("leap not synchronised"), "{}", f.detail);
    let leap = parse_chrony_tracking(&CHRONY_PPS.replace("Normal", "Insert second")).unwrap();
    assert_eq!(evaluate_chrony(&leap, &lim).status, Status::Warn);
    let mut big = parse_chrony_tracking(CHRONY_PPS).unwrap();
    big.system_offset_s = -0.050;
    assert_eq!(evaluate_chrony(&big, &lim).status, Status::Fail);
}

fn script(dir: &Path, name: &str, body: &str) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join(name);
    fs::write(&p, format!("#!/bin/sh\n{body}\n")).unwrap();
    fs::set_permissions(&p, fs::Permissions::from_mode(0o755)).unwrap();
    p
}

#[test]
fn chronyc_is_found_run_and_killed_when_it_hangs() {
    let t = tempfile::tempdir().unwrap();
    let lim = ClockLimits::for_budget(440.0);
    assert_eq!(find_in_path("chronyc", t.path().as_os_str()), None);
    let f = check_chrony(None, &lim);
    assert_eq!(f.status, Status::Ok);
    assert!(f.detail.starts_with("chronyc not on PATH"), "{}", f.detail);

    let good = script(
        t.path(),
        "chronyc",
        &format!(
            "[ \"$*\" = \"-n -c tracking\" ] || exit 3\nprintf '%s' '{}'",
            CHRONY_PPS.trim()
        ),
    );
    let path = std::env::join_paths([Path::new("/nonexistent"), t.path()]).unwrap();
    assert_eq!(find_in_path("chronyc", &path), Some(good.clone()));
    let f = check_chrony(Some(&good), &lim);
    assert_eq!(f.status, Status::Ok, "{f:?}");
    assert!(f.detail.starts_with("reference PPS"), "{}", f.detail);

    let down = script(
        t.path(),
        "chronyc-down",
        "echo '506 Cannot talk to daemon' >&2; exit 1",
    );
    let f = check_chrony(Some(&down), &lim);
    assert_eq!(f.status, Status::Warn);
    assert!(
        f.detail.contains("506 Cannot talk to daemon"),
        "{}",
        f.detail
    );

    let hang = script(t.path(), "chronyc-hang", "exec sleep 30");
    let start = std::time::Instant::now();
    let e = run_chronyc(&hang, std::time::Duration::from_millis(200)).unwrap_err();
    assert!(start.elapsed() < std::time::Duration::from_secs(5));
    assert!(e.contains("did not answer within 0.2 s"), "{e}");
}

#[test]
fn clock_findings_join_the_report_and_fail_the_exit_status() {
    let lim = ClockLimits::for_budget(440.0);
    let mut f = vec![
        Finding::ok("preempt-rt", "x"),
        evaluate_kernel_clock(&synced(), &lim),
    ];
    assert_eq!(exit_status(&f, true), 0);
    f.push(evaluate_kernel_clock(
        &KernelClock {
            status: timex::STA_UNSYNC,
            ..synced()
        },
        &lim,
    ));
    assert_eq!(exit_status(&f, false), 1);
    let text = render(&f);
    assert!(
        text.contains("fail  clock-sync     NOT synchronised"),
        "{text}"
    );
    assert!(text.ends_with("2 ok, 0 warn, 1 fail\n"), "{text}");
    // the live checks run and give two findings
    let live = check_clock(&lim);
    assert_eq!(
        live.iter().map(|f| f.check).collect::<Vec<_>>(),
        ["clock-sync", "chrony"]
    );
}
