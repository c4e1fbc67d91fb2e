//! slcan: the Lawicel CAN232/CANUSB ASCII protocol spoken by most USB-CAN adapters.
//!
//! Every command and frame is one ASCII line terminated by `\r`:
//! - `tiiildd..` 11-bit data frame (3 hex id digits, 1 dlc digit, 2 hex per byte),
//! - `Tiiiiiiiildd..` 29-bit data frame, `riiil` / `Riiiiiiiil` remote frames,
//! - `O` open, `C` close, `S0`..`S8` bit rate (10k, 20k, 50k, 100k, 125k, 250k, 500k,
//!   800k, 1M), `L` open listen-only.
//!
//! The adapter answers a command with `\r` (ok) or BEL `\x07` (error), and a
//! transmitted frame with `z\r` (11-bit) or `Z\r` (29-bit). Received frames may carry
//! a 4-hex-digit millisecond timestamp after the data when the adapter's timestamp
//! option is on; the decoder accepts and drops it.

use super::can::{CanError, CanFrame, CanId};

/// Longest line: `T` + 8 id + 1 dlc + 16 data + 4 timestamp.
pub const MAX_LINE: usize = 30;
const BEL: u8 = 0x07;

/// Bit rates selected by `S0`..`S8`, bit/s.
pub const BITRATES: [u32; 9] = [
    10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000,
];

/// Index `n` of `Sn` for a bit rate.
pub fn bitrate_code(bitrate: u32) -> Option<u8> {
    BITRATES.iter().position(|&b| b == bitrate).map(|i| i as u8)
}

/// Adapter commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    Open,
    Close,
    ListenOnly,
    /// `Sn`, n = 0..=8.
    Bitrate(u8),
}

/// One decoded line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A CAN frame (received by an adapter, or to transmit when seen by a node).
    Frame(CanFrame),
    /// A command line (seen by the adapter side / the emulator).
    Command(Command),
    /// Bare `\r`: the previous command succeeded.
    Ok,
    /// BEL: the previous command failed.
    Error,
    /// `z\r` / `Z\r`: the adapter queued a frame for transmission.
    Transmitted,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SlcanError {
    #[error("slcan line longer than {MAX_LINE} characters")]
    LineTooLong,
    #[error("non-hex character {byte:#04x} at position {pos}")]
    BadHex { pos: usize, byte: u8 },
    #[error("slcan '{kind}' line has {len} characters, not what its dlc implies")]
    BadLength { kind: char, len: usize },
    #[error("data length code {0} exceeds 8")]
    BadDlc(u8),
    #[error("bit rate code S{0} outside S0..S8")]
    BadBitrate(u8),
    #[error("unknown slcan command {0:#04x}")]
    UnknownCommand(u8),
    #[error(transparent)]
    Can(#[from] CanError),
}

fn hex_digit(b: u8, pos: usize) -> Result<u8, SlcanError> {
    match b {
        b'0'..=b'9' => Ok(b - b'0'),
        b'a'..=b'f' => Ok(b - b'a' + 10),
        b'A'..=b'F' => Ok(b - b'A' + 10),
        _ => Err(SlcanError::BadHex { pos, byte: b }),
    }
}

fn hex_value(line: &[u8], start: usize, digits: usize) -> Result<u32, SlcanError> {
    let mut v = 0u32;
    for (i, &b) in line.iter().enumerate().skip(start).take(digits) {
        v = (v << 4) | u32::from(hex_digit(b, i)?);
    }
    Ok(v)
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

/// Encode a frame line (with the trailing `\r`) into `out`; returns its length.
pub fn encode_frame(frame: &CanFrame, out: &mut [u8; MAX_LINE]) -> usize {
    let (kind, digits) = match (frame.id(), frame.is_remote()) {
        (CanId::Standard(_), false) => (b't', 3),
        (CanId::Standard(_), true) => (b'r', 3),
        (CanId::Extended(_), false) => (b'T', 8),
        (CanId::Extended(_), true) => (b'R', 8),
    };
    out[0] = kind;
    let id = frame.id().raw();
    for i in 0..digits {
        out[1 + i] = HEX[((id >> (4 * (digits - 1 - i))) & 0xF) as usize];
    }
    let mut n = 1 + digits;
    out[n] = b'0' + frame.len() as u8;
    n += 1;
    for &b in frame.data() {
        out[n] = HEX[(b >> 4) as usize];
        out[n + 1] = HEX[(b & 0xF) as usize];
        n += 2;
    }
    out[n] = b'\r';
    n + 1
}

/// Encode an adapter command (with `\r`).
pub fn encode_command(cmd: Command, out: &mut [u8; MAX_LINE]) -> usize {
    match cmd {
        Command::Open => out[0] = b'O',
        Command::Close => out[0] = b'C',
        Command::ListenOnly => out[0] = b'L',
        Command::Bitrate(n) => {
            out[0] = b'S';
            out[1] = b'0' + n.min(8);
            out[2] = b'\r';
            return 3;
        }
    }
    out[1] = b'\r';
    2
}

fn parse_frame(line: &[u8]) -> Result<CanFrame, SlcanError> {
    let kind = line[0];
    let (digits, remote) = match kind {
        b't' => (3, false),
        b'r' => (3, true),
        b'T' => (8, false),
        _ => (8, true),
    };
    let len = line.len();
    if len < 2 + digits {
        return Err(SlcanError::BadLength {
            kind: kind as char,
            len,
        });
    }
    let id = hex_value(line, 1, digits)?;
    let dlc = hex_digit(line[1 + digits], 1 + digits)?;
    if dlc > 8 {
        return Err(SlcanError::BadDlc(dlc));
    }
    let body = 2 + digits + if remote { 0 } else { 2 * dlc as usize };
    if len != body && len != body + 4 {
        return Err(SlcanError::BadLength {
            kind: kind as char,
            len,
        });
    }
    if len == body + 4 {
        hex_value(line, body, 4)?;
    }
    let id = if digits == 3 {
        CanId::standard(id as u16)?
    } else {
        CanId::extended(id)?
    };
    if remote {
        return Ok(CanFrame::remote_frame(id, dlc)?);
    }
    let mut data = [0u8; 8];
    for (i, d) in data[..dlc as usize].iter_mut().enumerate() {
        *d = hex_value(line, 2 + digits + 2 * i, 2)? as u8;
    }
    Ok(CanFrame::data_frame(id, &data[..dlc as usize])?)
}

fn parse_line(line: &[u8]) -> Result<Event, SlcanError> {
    let Some(&first) = line.first() else {
        return Ok(Event::Ok);
    };
    match first {
        b't' | b'T' | b'r' | b'R' => {
            // An adapter's `z`/`Z` ack is one char; a frame line is longer.
            parse_frame(line).map(Event::Frame)
        }
        b'z' | b'Z' if line.len() == 1 => Ok(Event::Transmitted),
        b'O' if line.len() == 1 => Ok(Event::Command(Command::Open)),
        b'C' if line.len() == 1 => Ok(Event::Command(Command::Close)),
        b'L' if line.len() == 1 => Ok(Event::Command(Command::ListenOnly)),
        b'S' if line.len() == 2 => {
            let n = hex_digit(line[1], 1)?;
            if n > 8 {
                return Err(SlcanError::BadBitrate(n));
            }
            Ok(Event::Command(Command::Bitrate(n)))
        }
        other => Err(SlcanError::UnknownCommand(other)),
    }
}

/// Line decoder over a byte stream. Fixed buffer; an over-long line is reported once
/// at its `\r` and decoding resumes with the next line.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: [u8; MAX_LINE],
    len: usize,
    overflow: bool,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    pub fn new() -> Self {
        Self {
            buf: [0; MAX_LINE],
            len: 0,
            overflow: false,
        }
    }

    /// Push one byte; returns an event or error when a line ends.
    pub fn push(&mut self, b: u8) -> Option<Result<Event, SlcanError>> {
        match b {
            b'\r' => {
                let res = if self.overflow {
                    Err(SlcanError::LineTooLong)
                } else {
                    parse_line(&self.buf[..self.len])
                };
                self.len = 0;
                self.overflow = false;
                Some(res)
            }
            BEL => {
                self.len = 0;
                self.overflow = false;
                Some(Ok(Event::Error))
            }
            // Some adapters send CR LF.
            b'\n' => None,
            _ => {
                if self.len == MAX_LINE {
                    self.overflow = true;
                } else {
                    self.buf[self.len] = b;
                    self.len += 1;
                }
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_all(s: &[u8]) -> Vec<Result<Event, SlcanError>> {
        let mut d = Decoder::new();
        s.iter().filter_map(|&b| d.push(b)).collect()
    }

    #[test]
    fn lawicel_examples() {
        // From the CAN232 manual: "t10021133" = id 0x100, 2 bytes 0x11 0x33.
        let ev = decode_all(b"t10021133\r");
        let Ok(Event::Frame(f)) = ev[0] else {
            panic!("{ev:?}")
        };
        assert_eq!(f.id(), CanId::Standard(0x100));
        assert_eq!(f.data(), &[0x11, 0x33]);
        // "T0000010021133" = 29-bit id 0x100.
        let ev = decode_all(b"T0000010021133\r");
        let Ok(Event::Frame(f)) = ev[0] else {
            panic!("{ev:?}")
        };
        assert_eq!(f.id(), CanId::Extended(0x100));
        // "r1002" remote frame, dlc 2.
        let ev = decode_all(b"r1002\r");
        let Ok(Event::Frame(f)) = ev[0] else {
            panic!("{ev:?}")
        };
        assert!(f.is_remote());
        assert_eq!(f.len(), 2);
        assert_eq!(
            decode_all(b"S6\rO\r\r\x07z\rC\r"),
            vec![
                Ok(Event::Command(Command::Bitrate(6))),
                Ok(Event::Command(Command::Open)),
                Ok(Event::Ok),
                Ok(Event::Error),
                Ok(Event::Transmitted),
                Ok(Event::Command(Command::Close)),
            ]
        );
    }

    #[test]
    fn encode_matches_manual() {
        let mut out = [0; MAX_LINE];
        let f = CanFrame::data_frame(CanId::Standard(0x100), &[0x11, 0x33]).unwrap();
        let n = encode_frame(&f, &mut out);
        assert_eq!(&out[..n], b"t10021133\r");
        let f = CanFrame::data_frame(CanId::Extended(0x1ABCDEF0), &[]).unwrap();
        let n = encode_frame(&f, &mut out);
        assert_eq!(&out[..n], b"T1ABCDEF00\r");
        let n = encode_command(Command::Bitrate(bitrate_code(500_000).unwrap()), &mut out);
        assert_eq!(&out[..n], b"S6\r");
    }

    #[test]
    fn timestamp_suffix_accepted() {
        let ev = decode_all(b"t1001AA1F3C\r");
        let Ok(Event::Frame(f)) = ev[0] else {
            panic!("{ev:?}")
        };
        assert_eq!(f.data(), &[0xAA]);
    }

    #[test]
    fn errors_are_specific() {
        assert_eq!(decode_all(b"t1009\r"), vec![Err(SlcanError::BadDlc(9))]);
        assert_eq!(
            decode_all(b"t10021\r"),
            vec![Err(SlcanError::BadLength { kind: 't', len: 6 })]
        );
        assert_eq!(
            decode_all(b"tG000\r"),
            vec![Err(SlcanError::BadHex { pos: 1, byte: b'G' })]
        );
        assert_eq!(
            decode_all(b"t8000\r"),
            vec![Err(CanError::IdOutOfRange {
                id: 0x800,
                extended: false
            }
            .into())]
        );
        assert_eq!(decode_all(b"S9\r"), vec![Err(SlcanError::BadBitrate(9))]);
        assert_eq!(
            decode_all(b"X\r"),
            vec![Err(SlcanError::UnknownCommand(b'X'))]
        );
        let mut long = vec![b't'; 40];
        long.extend_from_slice(b"\rt0010\r");
        let ev = decode_all(&long);
        assert_eq!(ev[0], Err(SlcanError::LineTooLong));
        assert!(matches!(ev[1], Ok(Event::Frame(_))));
    }
}
