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

    // The DTU re-dials (new socket) after its old one went silent for longer than
    // takeover_after (default 2 s; the half-open socket a radio drop leaves behind):
    // the newcomer takes over, counted as a takeover.
    std::thread::sleep(open.takeover_after() + Duration::from_millis(100));
    let mut dtu2 = TcpStream::connect(open.local_addr()).unwrap();
    dtu2.write_all(b"x").unwrap();
    assert_eq!(read_until(&mut open, 1, Duration::from_secs(2)), b"x");
    assert_eq!(open.stats().connects, 2);
    assert_eq!(open.stats().disconnects, 1);
    assert_eq!(open.stats().takeovers, 1);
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

/// Writes `chunk` every 20 ms from a thread until told to stop.
fn stream_from(
    mut s: TcpStream,
    chunk: &'static [u8],
) -> (
    std::sync::mpsc::Sender<()>,
    std::thread::JoinHandle<TcpStream>,
) {
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    let h = std::thread::spawn(move || {
        while rx.try_recv().is_err() {
            if s.write_all(chunk).is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        s
    });
    (tx, h)
}

/// Reads for `within`, returns what came.
fn read_for(link: &mut dyn Link, within: Duration) -> Vec<u8> {
    let deadline = Instant::now() + within;
    let mut got = Vec::new();
    let mut buf = [0u8; 256];
    while Instant::now() < deadline {
        if let ReadOutcome::Data(n) = link
            .read_timeout(&mut buf, Duration::from_millis(10))
            .unwrap()
        {
            got.extend_from_slice(&buf[..n]);
        }
    }
    got
}

#[test]
fn tcp_server_keeps_a_delivering_peer_and_refuses_a_second_allowed_connection() {
    let mut server = TcpServerLink::bind_with(
        "127.0.0.1:0",
        vec!["127.0.0.1".parse::<PeerRule>().unwrap()],
        Duration::from_millis(300),
    )
    .unwrap();
    let first = TcpStream::connect(server.local_addr()).unwrap();
    let first_addr = first.local_addr().unwrap();
    let (stop, h) = stream_from(first, b"A");
    assert!(
        read_until(&mut server, 3, Duration::from_secs(2))
            .iter()
            .all(|&b| b == b'A')
    );
    // Same allowed address, second connection, while the first streams.
    let mut intruder = TcpStream::connect(server.local_addr()).unwrap();
    intruder.write_all(b"BBBB").unwrap();
    let got = read_for(&mut server, Duration::from_millis(600));
    assert!(!got.is_empty(), "the first peer's bytes stopped");
    assert!(
        got.iter().all(|&b| b == b'A'),
        "intruder bytes delivered: {got:?}"
    );
    assert_eq!(server.peer(), Some(first_addr));
    let st = server.stats();
    assert_eq!(
        (st.connects, st.busy_refusals, st.takeovers),
        (1, 1, 0),
        "{st:?}"
    );
    assert_eq!(server.last_rejected(), Some(intruder.local_addr().unwrap()));
    // The intruder's socket was closed at once.
    intruder
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let mut b = [0u8; 4];
    assert!(matches!(intruder.read(&mut b), Ok(0) | Err(_)));
    stop.send(()).unwrap();
    let _first = h.join().unwrap();
}

#[test]
fn tcp_server_lets_a_newcomer_take_over_from_a_silent_peer_or_one_that_left() {
    let mut server = TcpServerLink::bind_with(
        "127.0.0.1:0",
        vec!["127.0.0.1".parse::<PeerRule>().unwrap()],
        Duration::from_millis(200),
    )
    .unwrap();
    let mut first = TcpStream::connect(server.local_addr()).unwrap();
    first.write_all(b"A").unwrap();
    assert_eq!(read_until(&mut server, 1, Duration::from_secs(2)), b"A");
    // First goes silent (socket left open, like a half-open DTU link).
    std::thread::sleep(Duration::from_millis(350));
    let mut second = TcpStream::connect(server.local_addr()).unwrap();
    second.write_all(b"B").unwrap();
    assert_eq!(read_until(&mut server, 1, Duration::from_secs(2)), b"B");
    assert_eq!(server.peer(), Some(second.local_addr().unwrap()));
    assert_eq!(server.stats().takeovers, 1);
    // Late bytes of the old socket are not read any more.
    let _ = first.write_all(b"AAAA");
    second.write_all(b"B").unwrap();
    let got = read_for(&mut server, Duration::from_millis(200));
    assert_eq!(got, b"B");
    // A peer that closed is no obstacle and no takeover: its EOF says it left.
    drop(second);
    let mut third = TcpStream::connect(server.local_addr()).unwrap();
    third.write_all(b"C").unwrap();
    let got = read_until(&mut server, 1, Duration::from_secs(2));
    assert_eq!(got, b"C");
    let st = server.stats();
    assert_eq!(
        (st.connects, st.takeovers, st.busy_refusals),
        (3, 1, 0),
        "{st:?}"
    );
}
