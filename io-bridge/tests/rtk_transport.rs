//! Transport behaviour over real loopback TCP sockets.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use io_bridge::transport::{Backoff, Link, PeerRule, ReadOutcome, TcpClientLink, TcpServerLink};

fn read_until(link: &mut dyn Link, want: usize, within: Duration) -> Vec<u8> {
    let deadline = Instant::now() + within;
    let mut got = Vec::new();
    let mut buf = [0u8; 256];
    while got.len() < want && Instant::now() < deadline {
        if let ReadOutcome::Data(n) = link
            .read_timeout(&mut buf, Duration::from_millis(20))
            .unwrap()
        {
            got.extend_from_slice(&buf[..n]);
        }
    }
    got
}

#[test]
fn tcp_client_reports_loss_and_reconnects_when_device_returns() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let mut client = TcpClientLink::new(
        addr.to_string(),
        Duration::from_millis(200),
        Backoff::new(Duration::from_millis(10), Duration::from_millis(40)),
    );
    assert!(!client.is_connected());
    assert!(client.try_connect().unwrap());
    let (mut dev, _) = listener.accept().unwrap();
    dev.write_all(b"hello").unwrap();
    assert_eq!(read_until(&mut client, 5, Duration::from_secs(2)), b"hello");

    // The device disappears entirely: socket closed and nobody listening.
    drop(dev);
    drop(listener);
    let mut buf = [0u8; 16];
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        let r = client
            .read_timeout(&mut buf, Duration::from_millis(20))
            .unwrap();
        if r == ReadOutcome::Closed {
            break;
        }
        assert!(Instant::now() < deadline, "loss never reported");
    }
    assert!(!client.is_connected());
    assert_eq!(client.stats().disconnects, 1);
    // While it is gone, attempts fail and are counted, reads stay bounded.
    let t0 = Instant::now();
    for _ in 0..5 {
        assert_eq!(
            client
                .read_timeout(&mut buf, Duration::from_millis(30))
                .unwrap(),
            ReadOutcome::Timeout
        );
    }
    assert!(t0.elapsed() < Duration::from_secs(2));
    assert!(client.stats().failures >= 1, "{:?}", client.stats());

    // It comes back on the same port.
    let listener = TcpListener::bind(addr).unwrap();
    let deadline = Instant::now() + Duration::from_secs(3);
    while !client.is_connected() {
        let _ = client
            .read_timeout(&mut buf, Duration::from_millis(20))
            .unwrap();
        assert!(Instant::now() < deadline, "never reconnected");
    }
    let (mut dev, _) = listener.accept().unwrap();
    dev.write_all(b"again").unwrap();
    assert_eq!(read_until(&mut client, 5, Duration::from_secs(2)), b"again");
    assert_eq!(client.stats().connects, 2);
}

#[test]
fn tcp_server_drops_peers_not_on_the_allowlist() {
    // Only 127.0.0.2 allowed: our connection from 127.0.0.1 must be refused.
    let mut strict = TcpServerLink::bind(
        "127.0.0.1:0",
        vec!["127.0.0.2".parse::<PeerRule>().unwrap()],
    )
    .unwrap();
    let mut intruder = TcpStream::connect(strict.local_addr()).unwrap();
    let mut buf = [0u8; 16];
    assert_eq!(
        strict
            .read_timeout(&mut buf, Duration::from_millis(100))
            .unwrap(),
        ReadOutcome::Timeout
    );
    assert!(!strict.is_connected());
    assert_eq!(strict.stats().failures, 1);
    assert_eq!(strict.last_rejected(), Some(intruder.local_addr().unwrap()));
    // The intruder sees its connection closed.
    intruder
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let mut b = [0u8; 4];
    assert!(matches!(intruder.read(&mut b), Ok(0) | Err(_)));

    // The same connection from an allowed address is kept and carries data.
    let mut open = TcpServerLink::bind(
        "127.0.0.1:0",
        vec!["127.0.0.1".parse::<PeerRule>().unwrap()],
    )
    .unwrap();
    let mut dtu = TcpStream::connect(open.local_addr()).unwrap();
    dtu.write_all(b"$GN").unwrap();
    assert_eq!(read_until(&mut open, 3, Duration::from_secs(2)), b"$GN");
    assert_eq!(open.peer(), Some(dtu.local_addr().unwrap()));
    open.write_all_timeout(b"ok", Duration::from_secs(1))
        .unwrap();
    dtu.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    dtu.read_exact(&mut b[..2]).unwrap();
    assert_eq!(&b[..2], b"ok");

    // The DTU re-dials (new socket): the server follows it and reports the old one lost.
    let mut dtu2 = TcpStream::connect(open.local_addr()).unwrap();
    dtu2.write_all(b"x").unwrap();
    assert_eq!(read_until(&mut open, 1, Duration::from_secs(2)), b"x");
    assert_eq!(open.stats().connects, 2);
    assert_eq!(open.stats().disconnects, 1);
    drop(dtu);
    drop(dtu2);
    let deadline = Instant::now() + Duration::from_secs(2);
    while open.is_connected() {
        let _ = open
            .read_timeout(&mut buf, Duration::from_millis(20))
            .unwrap();
        assert!(Instant::now() < deadline, "loss never noticed");
    }
}
