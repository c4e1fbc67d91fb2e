//! The example configuration of deploy/etc/fieldctl goes through the same loaders and
//! validation as the processes use, so the shipped example cannot drift from the code.
use std::path::PathBuf;

fn etc() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/etc/fieldctl")
}

fn read(name: &str) -> String {
    std::fs::read_to_string(etc().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn stack_file_validates_and_runs_at_real_time() {
    let cfg = supervisor::config::StackConfig::load(&etc().join("stack.toml")).unwrap();
    assert_eq!(cfg.time_scale, 1.0);
    assert_eq!(cfg.processes.len(), 7);
}

#[test]
fn kernel_config_validates_with_strict_real_time() {
    use fieldctl_kernel::config::{KernelConfig, Overrides, Policy};
    let k = KernelConfig::load(&etc().join("kernel.toml"), &Overrides::default()).unwrap();
    assert_eq!(k.rt.sched_fifo, Some((80, Policy::Strict)));
    assert_eq!(k.rt.cpu, Some((1, Policy::Strict)));
    assert_eq!(k.rt.mlockall, Some(Policy::Strict));
}

#[test]
fn bridge_configs_validate() {
    use io_bridge::gnss::bridge::{Overrides, RawBridgeConfig};
    let ov = Overrides {
        instance: Some("irrigator".into()),
        time_scale: None,
        sim_clock: None,
        addr: None,
    };
    for i in 0..5 {
        let name = format!("rtk-tower{i}.toml");
        RawBridgeConfig::from_toml(&read(&name))
            .unwrap_or_else(|e| panic!("{name}: {e}"))
            .validate(&ov)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let vfd = io_bridge::fieldbus::vfd_config::RawVfdConfig::parse(&read("vfd.toml"))
        .unwrap()
        .validate()
        .unwrap();
    assert_eq!(vfd.drives.len(), 6);
}
