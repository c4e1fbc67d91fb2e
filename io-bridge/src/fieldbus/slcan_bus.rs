//! A [`CanBus`] over an slcan (Lawicel ASCII) adapter on a byte link (USB CDC serial
//! port or a pty): opens the channel (`C`, `Sn`, `O`), encodes frames as `t`/`T`
//! lines and decodes received lines, skipping the adapter's `\r`/`z` acks.

use std::io;
use std::time::{Duration, Instant};

use super::can::{CanBus, CanFrame};
use super::slcan::{self, Command, Decoder, Event, MAX_LINE};
use crate::transport::{Link, ReadOutcome, TransportError};

/// Counters of the adapter link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SlcanStats {
    pub frames_rx: u64,
    pub frames_tx: u64,
    /// Lines the decoder rejected (noise, truncation).
    pub bad_lines: u64,
    /// BEL replies (the adapter refused a command or frame).
    pub refused: u64,
}

/// Opening the adapter failed.
#[derive(Debug, thiserror::Error)]
pub enum SlcanOpenError {
    #[error(
        "CAN bit rate {0} bit/s is not an slcan rate (10k, 20k, 50k, 100k, 125k, 250k, 500k, 800k, 1M)"
    )]
    Bitrate(u32),
    #[error("slcan adapter refused {0}")]
    Refused(&'static str),
    #[error("slcan adapter did not answer {0}")]
    NoAnswer(&'static str),
    #[error(transparent)]
    Transport(#[from] TransportError),
}

/// An slcan adapter.
pub struct SlcanBus {
    link: Box<dyn Link>,
    decoder: Decoder,
    rx: [u8; 256],
    rx_len: usize,
    rx_pos: usize,
    /// The link reported end of file / hang-up.
    lost: bool,
    pub stats: SlcanStats,
}

fn to_io(e: TransportError) -> io::Error {
    match e {
        TransportError::Io(e) => e,
        other => io::Error::other(other.to_string()),
    }
}

impl SlcanBus {
    /// Close (ignoring the answer: it may be closed already), set the bit rate, open.
    pub fn open(
        link: Box<dyn Link>,
        bitrate: u32,
        timeout: Duration,
    ) -> Result<Self, SlcanOpenError> {
        let code = slcan::bitrate_code(bitrate).ok_or(SlcanOpenError::Bitrate(bitrate))?;
        let mut bus = Self {
            link,
            decoder: Decoder::new(),
            rx: [0; 256],
            rx_len: 0,
            rx_pos: 0,
            lost: false,
            stats: SlcanStats::default(),
        };
        let _ = bus.command(Command::Close, "C", timeout);
        bus.command(Command::Bitrate(code), "S", timeout)?;
        bus.command(Command::Open, "O", timeout)?;
        Ok(bus)
    }

    fn command(
        &mut self,
        cmd: Command,
        name: &'static str,
        timeout: Duration,
    ) -> Result<(), SlcanOpenError> {
        let mut line = [0u8; MAX_LINE];
        let n = slcan::encode_command(cmd, &mut line);
        self.link.write_all_timeout(&line[..n], timeout)?;
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(SlcanOpenError::NoAnswer(name));
            }
            match self.next_event(left)? {
                Some(Ok(Event::Ok)) => return Ok(()),
                Some(Ok(Event::Error)) => {
                    self.stats.refused += 1;
                    return Err(SlcanOpenError::Refused(name));
                }
                Some(Ok(Event::Frame(_))) => self.stats.frames_rx += 1,
                Some(_) => {}
                None => return Err(SlcanOpenError::NoAnswer(name)),
            }
        }
    }

    /// The next decoded line within `timeout`, `None` on timeout or closed link.
    fn next_event(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<Result<Event, slcan::SlcanError>>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            while self.rx_pos < self.rx_len {
                let b = self.rx[self.rx_pos];
                self.rx_pos += 1;
                if let Some(ev) = self.decoder.push(b) {
                    return Ok(Some(ev));
                }
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.link.read_timeout(&mut self.rx, left)? {
                ReadOutcome::Data(n) => {
                    self.rx_len = n;
                    self.rx_pos = 0;
                }
                ReadOutcome::Timeout => return Ok(None),
                ReadOutcome::Closed => {
                    self.lost = true;
                    return Ok(None);
                }
            }
            if Instant::now() >= deadline && self.rx_pos >= self.rx_len {
                return Ok(None);
            }
        }
    }
}

impl CanBus for SlcanBus {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()> {
        let mut line = [0u8; MAX_LINE];
        let n = slcan::encode_frame(frame, &mut line);
        // One line is < 30 bytes; an adapter that does not take it in 20 ms is stuck.
        self.link
            .write_all_timeout(&line[..n], Duration::from_millis(20))
            .map_err(to_io)?;
        self.stats.frames_tx += 1;
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.next_event(left).map_err(to_io)? {
                Some(Ok(Event::Frame(f))) => {
                    self.stats.frames_rx += 1;
                    return Ok(Some(f));
                }
                Some(Ok(Event::Error)) => self.stats.refused += 1,
                Some(Ok(_)) => {}
                Some(Err(_)) => self.stats.bad_lines += 1,
                None => return Ok(None),
            }
            if Instant::now() >= deadline && self.rx_pos >= self.rx_len {
                return Ok(None);
            }
        }
    }

    fn describe(&self) -> String {
        format!("slcan on {}", self.link.describe())
    }

    fn is_lost(&self) -> bool {
        self.lost
    }
}

#[cfg(test)]
mod tests {
    use super::super::can::CanId;
    use super::super::emulator::{SteerNode, SteerParams};
    use super::*;
    use crate::transport::PtyPair;
    use crate::transport::{SerialLink, SerialSettings};

    #[test]
    fn opens_an_emulated_adapter_on_a_pty_and_exchanges_frames() {
        let pty = PtyPair::open().unwrap();
        let slave = SerialLink::open(&SerialSettings::new(pty.slave_path(), 115_200)).unwrap();
        let mut master = pty.into_master_link();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop2 = stop.clone();
        let emu = std::thread::spawn(move || {
            let mut node = SteerNode::new(SteerParams::default());
            let mut buf = [0u8; 256];
            let mut out = Vec::new();
            let t0 = Instant::now();
            while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
                out.clear();
                let now = t0.elapsed().as_micros() as u64;
                if let Ok(ReadOutcome::Data(n)) =
                    master.read_timeout(&mut buf, Duration::from_millis(2))
                {
                    node.on_bytes(&buf[..n], now, &mut out);
                    // Noise on the wire: the bridge side must skip it.
                    out.extend_from_slice(b"t1X\r");
                }
                node.step(now, &mut out);
                let _ = master.write_all_timeout(&out, Duration::from_millis(100));
            }
            node
        });
        let mut bus = SlcanBus::open(Box::new(slave), 500_000, Duration::from_secs(5)).unwrap();
        let map = super::super::canopen::FrameMap::default();
        bus.send(&map.nmt(super::super::canopen::NMT_START, 0))
            .unwrap();
        // Heartbeats / TPDOs arrive from the started nodes.
        let t0 = Instant::now();
        let mut got = None;
        while t0.elapsed() < Duration::from_secs(10) {
            if let Some(f) = bus.recv(Duration::from_millis(50)).unwrap()
                && matches!(f.id(), CanId::Standard(id) if id & 0x780 == 0x180)
            {
                got = Some(f);
                break;
            }
        }
        assert!(got.is_some(), "no TPDO1 from the emulated nodes");
        assert!(bus.stats.bad_lines >= 1, "{:?}", bus.stats);
        assert!(!bus.is_lost());
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let node = emu.join().unwrap();
        // The emulator thread owned the master: the adapter is gone now (frames still
        // buffered come first).
        let t0 = Instant::now();
        while !bus.is_lost() && t0.elapsed() < Duration::from_secs(5) {
            let _ = bus.recv(Duration::from_millis(20)).unwrap();
        }
        assert!(bus.is_lost(), "a hung-up link is not reported lost");
        assert!(node.is_open());
        assert_eq!(node.bitrate, Some(6));
        assert!(
            SlcanBus::open(
                Box::new(PtyPair::open().unwrap().into_master_link()),
                33_000,
                Duration::from_millis(10)
            )
            .is_err()
        );
    }
}
