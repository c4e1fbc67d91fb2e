//! Unit tests of the transports.

use super::*;

#[test]
fn backoff_doubles_caps_and_resets() {
    let mut b = Backoff::new(Duration::from_millis(100), Duration::from_millis(350));
    assert_eq!(b.next_delay(), Duration::from_millis(100));
    assert_eq!(b.next_delay(), Duration::from_millis(200));
    assert_eq!(b.next_delay(), Duration::from_millis(350));
    assert_eq!(b.next_delay(), Duration::from_millis(350));
    b.reset();
    assert_eq!(b.next_delay(), Duration::from_millis(100));
}

#[test]
fn char_time_counts_parity_and_stop_bits() {
    let mut s = SerialSettings::new("/dev/null", 9600);
    assert_eq!(
        s.char_time(),
        Duration::from_nanos(10 * 1_000_000_000 / 9600)
    );
    s.parity = Parity::Even;
    assert_eq!(
        s.char_time(),
        Duration::from_nanos(11 * 1_000_000_000 / 9600)
    );
}

#[test]
fn peer_rules() {
    let ip: PeerRule = "10.0.0.7".parse().unwrap();
    let exact: PeerRule = "10.0.0.7:4001".parse().unwrap();
    assert!(ip.matches("10.0.0.7:5555".parse().unwrap()));
    assert!(!ip.matches("10.0.0.8:5555".parse().unwrap()));
    assert!(exact.matches("10.0.0.7:4001".parse().unwrap()));
    assert!(!exact.matches("10.0.0.7:4002".parse().unwrap()));
    // IPv4-mapped IPv6 from a dual-stack listener still matches.
    assert!(ip.matches("[::ffff:10.0.0.7]:1".parse().unwrap()));
    assert!("nonsense".parse::<PeerRule>().is_err());
}

#[test]
fn config_errors_name_the_field() {
    let bad: RawTransport =
        toml::from_str("kind = \"serial\"\npath = \"/dev/ttyS0\"\nbaud = 12345").unwrap();
    assert_eq!(bad.validate().unwrap_err().field, "baud");
    let open: RawTransport =
        toml::from_str("kind = \"tcp-server\"\nlisten = \"0.0.0.0:4001\"\nallowed_peers = []")
            .unwrap();
    assert_eq!(open.validate().unwrap_err().field, "allowed_peers");
    let server = |extra: &str| {
        toml::from_str::<RawTransport>(&format!(
            "kind = \"tcp-server\"\nlisten = \"0.0.0.0:4001\"\nallowed_peers = [\"10.0.0.7\"]\n{extra}"
        ))
        .unwrap()
        .validate()
    };
    match server("").unwrap() {
        TransportSpec::TcpServer { takeover_after, .. } => {
            assert_eq!(takeover_after, DEFAULT_TAKEOVER_AFTER)
        }
        other => panic!("wrong spec {other:?}"),
    }
    for bad in ["takeover_after_ms = 50", "takeover_after_ms = 60001"] {
        let e = server(bad).unwrap_err();
        assert_eq!(e.field, "takeover_after_ms");
        assert!(e.to_string().contains("transport.takeover_after_ms"), "{e}");
        assert!(e.message.contains("100..=60000"), "{e}");
    }
    let unknown =
        toml::from_str::<RawTransport>("kind = \"tcp-client\"\naddr = \"a:1\"\nretry = 3");
    assert!(unknown.is_err());
    let ok: RawTransport =
        toml::from_str("kind = \"tcp-client\"\naddr = \"127.0.0.1:5017\"\nbackoff_initial_ms = 50")
            .unwrap();
    match ok.validate().unwrap() {
        TransportSpec::TcpClient { backoff, .. } => {
            assert_eq!(backoff.initial, Duration::from_millis(50))
        }
        other => panic!("wrong spec {other:?}"),
    }
}

#[test]
fn pty_pair_carries_bytes_both_ways_raw() {
    let pair = PtyPair::open().unwrap();
    let path = pair.slave_path().to_owned();
    let mut master = pair.into_master_link();
    let mut slave = SerialLink::open(&SerialSettings::new(&path, 115200)).unwrap();
    // CR LF must pass untranslated (raw mode), no echo back to the master.
    master
        .write_all_timeout(b"$GPHDT,1.0,T*2B\r\n", Duration::from_secs(1))
        .unwrap();
    let mut buf = [0u8; 64];
    let mut got = Vec::new();
    while got.len() < 17 {
        match slave
            .read_timeout(&mut buf, Duration::from_secs(1))
            .unwrap()
        {
            ReadOutcome::Data(n) => got.extend_from_slice(&buf[..n]),
            other => panic!("unexpected {other:?}"),
        }
    }
    assert_eq!(got, b"$GPHDT,1.0,T*2B\r\n");
    assert_eq!(
        master
            .read_timeout(&mut buf, Duration::from_millis(50))
            .unwrap(),
        ReadOutcome::Timeout,
        "no echo expected"
    );
    slave
        .write_all_timeout(&[0x01, 0x03, 0x00], Duration::from_secs(1))
        .unwrap();
    assert_eq!(
        master
            .read_timeout(&mut buf, Duration::from_secs(1))
            .unwrap(),
        ReadOutcome::Data(3)
    );
    assert_eq!(&buf[..3], &[0x01, 0x03, 0x00]);
}

#[test]
fn read_timeout_is_bounded() {
    let pair = PtyPair::open().unwrap();
    let mut slave = SerialLink::open(&SerialSettings::new(pair.slave_path(), 9600)).unwrap();
    let t0 = Instant::now();
    let mut buf = [0u8; 8];
    assert_eq!(
        slave
            .read_timeout(&mut buf, Duration::from_millis(30))
            .unwrap(),
        ReadOutcome::Timeout
    );
    let el = t0.elapsed();
    assert!(
        el >= Duration::from_millis(29) && el < Duration::from_millis(500),
        "{el:?}"
    );
}
