//! Modbus RTU (serial line, "Modbus over Serial Line V1.02"): CRC-16/MODBUS, request
//! and response frames for function codes 03 (read holding registers), 06 (write single
//! register) and 16 (write multiple registers), exception responses, a master state
//! machine with response timeout and inter-frame silence, and the slave-side codec
//! used by the device emulators.
//!
//! Frames are `addr, function, data.., crc_lo, crc_hi` (CRC low byte first). Register
//! values are big-endian on the wire. Time is monotonic microseconds passed in.
//!
//! The same master runs over an RS-485 serial port and over a TCP stream to a
//! transparent 4G DTU (RTU frames carried as bytes, not Modbus TCP). On a stream the
//! gaps between bytes mean nothing, so the master frames responses by their expected
//! length and CRC and resynchronises past noise; on a serial line it also ends a
//! frame early at a 3.5-character silence.

use core::fmt;

/// Largest RTU frame (address + PDU of 253 bytes + CRC).
pub const MAX_FRAME: usize = 256;
/// Most registers one FC03 request may read (spec: 125).
pub const MAX_READ: u16 = 125;
/// Most registers one FC16 request may write (spec: 123).
pub const MAX_WRITE: usize = 123;

pub const FC_READ_HOLDING: u8 = 0x03;
pub const FC_WRITE_SINGLE: u8 = 0x06;
pub const FC_WRITE_MULTIPLE: u8 = 0x10;

/// CRC-16/MODBUS: polynomial 0x8005 reflected (0xA001), init 0xFFFF, no final xor.
/// Transmitted low byte first.
pub fn crc16(data: &[u8]) -> u16 {
    data.iter().fold(0xFFFF, |crc, &b| crc16_update(crc, b))
}

/// One byte more of a running CRC-16/MODBUS (start from 0xFFFF).
pub fn crc16_update(crc: u16, b: u8) -> u16 {
    let mut crc = crc ^ u16::from(b);
    for _ in 0..8 {
        if crc & 1 != 0 {
            crc = (crc >> 1) ^ 0xA001;
        } else {
            crc >>= 1;
        }
    }
    crc
}

/// CRC carried in the last two bytes of `frame` (low byte first), if it has them.
fn crc_in_frame(frame: &[u8]) -> Option<u16> {
    let n = frame.len();
    if n < 2 {
        return None;
    }
    Some(u16::from_le_bytes([frame[n - 2], frame[n - 1]]))
}

/// Modbus exception code carried in an exception response (function | 0x80).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ExceptionCode(pub u8);

impl ExceptionCode {
    pub const ILLEGAL_FUNCTION: Self = Self(0x01);
    pub const ILLEGAL_DATA_ADDRESS: Self = Self(0x02);
    pub const ILLEGAL_DATA_VALUE: Self = Self(0x03);
    pub const SERVER_DEVICE_FAILURE: Self = Self(0x04);
    pub const ACKNOWLEDGE: Self = Self(0x05);
    pub const SERVER_DEVICE_BUSY: Self = Self(0x06);
    pub const MEMORY_PARITY_ERROR: Self = Self(0x08);
    pub const GATEWAY_PATH_UNAVAILABLE: Self = Self(0x0A);
    pub const GATEWAY_TARGET_NO_RESPONSE: Self = Self(0x0B);

    /// Name from the Modbus application protocol specification, section 7.
    pub fn name(self) -> &'static str {
        match self.0 {
            0x01 => "illegal function",
            0x02 => "illegal data address",
            0x03 => "illegal data value",
            0x04 => "server device failure",
            0x05 => "acknowledge",
            0x06 => "server device busy",
            0x08 => "memory parity error",
            0x0A => "gateway path unavailable",
            0x0B => "gateway target device failed to respond",
            _ => "non-standard exception",
        }
    }
}

impl fmt::Display for ExceptionCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#04x} ({})", self.0, self.name())
    }
}

/// Everything that can go wrong with one Modbus transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ModbusError {
    #[error("bad CRC: computed {expected:#06x}, frame carries {got:#06x}")]
    BadCrc { expected: u16, got: u16 },
    #[error("slave {slave} answered function {function:#04x} with exception {code}")]
    Exception {
        slave: u8,
        function: u8,
        code: ExceptionCode,
    },
    #[error("no response within the response timeout")]
    Timeout,
    #[error("response truncated: {got} bytes received")]
    Truncated { got: usize },
    #[error("echo of the write does not match the request")]
    EchoMismatch,
    #[error("byte count {got} does not match {expected} requested")]
    BadByteCount { expected: usize, got: usize },
    #[error("frame of {len} bytes is too short or too long")]
    BadLength { len: usize },
    #[error("illegal request: {0}")]
    BadRequest(&'static str),
    #[error("a transaction is already in progress")]
    Busy,
    #[error("the bus has not been silent for 3.5 characters yet")]
    BusNotIdle,
}

/// A master request. FC16 values live in a fixed array.
// Fixed-size on purpose: no allocation per transaction.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    ReadHolding {
        slave: u8,
        start: u16,
        count: u16,
    },
    WriteSingle {
        slave: u8,
        addr: u16,
        value: u16,
    },
    WriteMultiple {
        slave: u8,
        start: u16,
        count: u16,
        values: [u16; MAX_WRITE],
    },
}

impl Request {
    /// FC16 request from a slice (1..=123 values).
    pub fn write_multiple(slave: u8, start: u16, values: &[u16]) -> Result<Self, ModbusError> {
        if values.is_empty() || values.len() > MAX_WRITE {
            return Err(ModbusError::BadRequest("FC16 writes 1..=123 registers"));
        }
        let mut v = [0u16; MAX_WRITE];
        v[..values.len()].copy_from_slice(values);
        Ok(Self::WriteMultiple {
            slave,
            start,
            count: values.len() as u16,
            values: v,
        })
    }

    pub fn slave(&self) -> u8 {
        match *self {
            Self::ReadHolding { slave, .. }
            | Self::WriteSingle { slave, .. }
            | Self::WriteMultiple { slave, .. } => slave,
        }
    }

    pub fn function(&self) -> u8 {
        match self {
            Self::ReadHolding { .. } => FC_READ_HOLDING,
            Self::WriteSingle { .. } => FC_WRITE_SINGLE,
            Self::WriteMultiple { .. } => FC_WRITE_MULTIPLE,
        }
    }

    /// Length of the normal (non-exception) response frame.
    pub fn response_len(&self) -> usize {
        match *self {
            Self::ReadHolding { count, .. } => 5 + 2 * count as usize,
            Self::WriteSingle { .. } | Self::WriteMultiple { .. } => 8,
        }
    }

    /// Whether a slave answers this request (address 0 is broadcast: no answer).
    pub fn expects_response(&self) -> bool {
        self.slave() != 0
    }

    fn validate(&self) -> Result<(), ModbusError> {
        match *self {
            Self::ReadHolding { slave, count, .. } => {
                if slave == 0 {
                    return Err(ModbusError::BadRequest("FC03 cannot be broadcast"));
                }
                if count == 0 || count > MAX_READ {
                    return Err(ModbusError::BadRequest("FC03 reads 1..=125 registers"));
                }
            }
            Self::WriteSingle { .. } => {}
            Self::WriteMultiple { count, .. } => {
                if count == 0 || count as usize > MAX_WRITE {
                    return Err(ModbusError::BadRequest("FC16 writes 1..=123 registers"));
                }
            }
        }
        if self.slave() > 247 {
            return Err(ModbusError::BadRequest("slave address must be 0..=247"));
        }
        Ok(())
    }

    /// Encode into `out`, CRC appended; returns the frame length.
    pub fn encode(&self, out: &mut [u8; MAX_FRAME]) -> Result<usize, ModbusError> {
        self.validate()?;
        out[0] = self.slave();
        out[1] = self.function();
        let n = match *self {
            Self::ReadHolding { start, count, .. } => {
                out[2..4].copy_from_slice(&start.to_be_bytes());
                out[4..6].copy_from_slice(&count.to_be_bytes());
                6
            }
            Self::WriteSingle { addr, value, .. } => {
                out[2..4].copy_from_slice(&addr.to_be_bytes());
                out[4..6].copy_from_slice(&value.to_be_bytes());
                6
            }
            Self::WriteMultiple {
                start,
                count,
                values,
                ..
            } => {
                out[2..4].copy_from_slice(&start.to_be_bytes());
                out[4..6].copy_from_slice(&count.to_be_bytes());
                out[6] = (count * 2) as u8;
                for (i, v) in values[..count as usize].iter().enumerate() {
                    out[7 + 2 * i..9 + 2 * i].copy_from_slice(&v.to_be_bytes());
                }
                7 + 2 * count as usize
            }
        };
        let crc = crc16(&out[..n]);
        out[n..n + 2].copy_from_slice(&crc.to_le_bytes());
        Ok(n + 2)
    }
}

/// A validated normal response.
// Fixed-size on purpose: no allocation per transaction.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Response {
    Registers {
        slave: u8,
        count: u16,
        values: [u16; MAX_READ as usize],
    },
    WriteSingle {
        slave: u8,
        addr: u16,
        value: u16,
    },
    WriteMultiple {
        slave: u8,
        start: u16,
        count: u16,
    },
}

impl Response {
    /// Registers read by FC03 (empty for write responses).
    pub fn registers(&self) -> &[u16] {
        match self {
            Self::Registers { count, values, .. } => &values[..*count as usize],
            _ => &[],
        }
    }
}

/// Decode a complete response frame (CRC included) to `req`.
pub fn decode_response(req: &Request, frame: &[u8]) -> Result<Response, ModbusError> {
    let len = frame.len();
    if !(5..=MAX_FRAME).contains(&len) {
        return Err(ModbusError::BadLength { len });
    }
    let expected = crc16(&frame[..len - 2]);
    let got = crc_in_frame(frame).unwrap_or(0);
    if expected != got {
        return Err(ModbusError::BadCrc { expected, got });
    }
    let slave = frame[0];
    let function = frame[1];
    if slave != req.slave() {
        return Err(ModbusError::EchoMismatch);
    }
    if function == req.function() | 0x80 {
        if len != 5 {
            return Err(ModbusError::BadLength { len });
        }
        return Err(ModbusError::Exception {
            slave,
            function: req.function(),
            code: ExceptionCode(frame[2]),
        });
    }
    if function != req.function() {
        return Err(ModbusError::EchoMismatch);
    }
    let be = |i: usize| u16::from_be_bytes([frame[i], frame[i + 1]]);
    match *req {
        Request::ReadHolding { count, .. } => {
            let bc = frame[2] as usize;
            if bc != 2 * count as usize {
                return Err(ModbusError::BadByteCount {
                    expected: 2 * count as usize,
                    got: bc,
                });
            }
            if len != 5 + bc {
                return Err(ModbusError::BadLength { len });
            }
            let mut values = [0u16; MAX_READ as usize];
            for (i, v) in values[..count as usize].iter_mut().enumerate() {
                *v = be(3 + 2 * i);
            }
            Ok(Response::Registers {
                slave,
                count,
                values,
            })
        }
        Request::WriteSingle { addr, value, .. } => {
            if len != 8 {
                return Err(ModbusError::BadLength { len });
            }
            if be(2) != addr || be(4) != value {
                return Err(ModbusError::EchoMismatch);
            }
            Ok(Response::WriteSingle { slave, addr, value })
        }
        Request::WriteMultiple { start, count, .. } => {
            if len != 8 {
                return Err(ModbusError::BadLength { len });
            }
            if be(2) != start || be(4) != count {
                return Err(ModbusError::EchoMismatch);
            }
            Ok(Response::WriteMultiple {
                slave,
                start,
                count,
            })
        }
    }
}

/// RTU character timing. Per the serial-line spec a character is 11 bits; at or
/// below 19200 baud the silences are 1.5 and 3.5 characters, above it they are fixed
/// at 750 us and 1750 us.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtuTiming {
    /// Inter-frame silence t3.5 in microseconds.
    pub t35_us: u64,
    /// Inter-character timeout t1.5 in microseconds.
    pub t15_us: u64,
    /// Time to send one character in microseconds.
    pub char_us: u64,
}

impl RtuTiming {
    pub fn for_baud(baud: u32) -> Result<Self, ModbusError> {
        if !(300..=4_000_000).contains(&baud) {
            return Err(ModbusError::BadRequest("baud rate must be 300..=4000000"));
        }
        let char_us = (11_000_000u64).div_ceil(u64::from(baud));
        let (t15_us, t35_us) = if baud > 19_200 {
            (750, 1750)
        } else {
            ((char_us * 3).div_ceil(2), (char_us * 7).div_ceil(2))
        };
        Ok(Self {
            t35_us,
            t15_us,
            char_us,
        })
    }
}

/// How the master frames responses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Link {
    /// RS-485 serial line: silence of t3.5 ends a frame and separates requests.
    Serial(RtuTiming),
    /// Byte stream (TCP to a transparent DTU): framing by length and CRC only.
    Stream,
}

/// Counters a bridge reports for the wire.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MasterStats {
    pub requests: u64,
    pub responses_ok: u64,
    pub crc_errors: u64,
    pub timeouts: u64,
    pub exceptions: u64,
    /// Bytes discarded while looking for a response frame.
    pub noise_bytes: u64,
    /// Other malformed responses (bad length, echo mismatch, byte count).
    pub malformed: u64,
    /// Late replies to timed-out requests, dropped while the bus was held for them.
    pub late_replies: u64,
}

// Fixed-size on purpose: no allocation per transaction.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    Awaiting { req: Request, deadline_us: u64 },
}

/// Modbus RTU master: one outstanding request at a time.
///
/// ```text
/// start(req, now) -> bytes to write;  feed(bytes, now) / poll(now) -> Some(result)
/// ```
/// `ready_at()` tells when the bus has been silent long enough for the next request.
#[derive(Debug, Clone)]
pub struct Master {
    link: Link,
    response_timeout_us: u64,
    state: State,
    rx: [u8; MAX_FRAME],
    rx_len: usize,
    last_rx_us: Option<u64>,
    tx_end_us: u64,
    requests_sent: bool,
    last_crc_error: Option<ModbusError>,
    last_other_error: Option<ModbusError>,
    /// Requests that timed out whose replies may still come (a slow slave, a host
    /// that did not read in time). A reply taken after such a timeout (the retry's,
    /// or the late one, same request) may be followed by the other one; it must not
    /// be taken for the next request's reply (same slave and function: a status word
    /// read as the fault register). So after such a reply the bus is held until the
    /// other reply came or [`LATE_HOLD_TIMEOUTS`] response timeouts passed.
    late_pending: u8,
    /// The slave of those requests, and when the last of them timed out (µs).
    late_slave: u8,
    late_since_us: u64,
    /// No new request before this (µs): waiting for a late reply.
    late_hold_until_us: u64,
    pub stats: MasterStats,
}

/// How long, in response timeouts, the bus is held for the second reply after a reply
/// that followed a timeout: the retry went out one timeout after the first request,
/// so its reply comes about one timeout after the first one.
pub const LATE_HOLD_TIMEOUTS: u64 = 2;

impl Master {
    pub fn new(link: Link, response_timeout_us: u64) -> Self {
        Self {
            link,
            response_timeout_us,
            state: State::Idle,
            rx: [0; MAX_FRAME],
            rx_len: 0,
            last_rx_us: None,
            tx_end_us: 0,
            requests_sent: false,
            last_crc_error: None,
            last_other_error: None,
            late_pending: 0,
            late_slave: 0,
            late_since_us: 0,
            late_hold_until_us: 0,
            stats: MasterStats::default(),
        }
    }

    pub fn link(&self) -> Link {
        self.link
    }

    pub fn is_idle(&self) -> bool {
        self.state == State::Idle
    }

    /// Earliest time a new request may be put on the wire.
    pub fn ready_at(&self) -> u64 {
        let line = match self.link {
            Link::Stream => self.tx_end_us,
            Link::Serial(t) => match (self.last_rx_us, self.requests_sent) {
                (None, false) => 0,
                (rx, _) => rx.unwrap_or(0).max(self.tx_end_us) + t.t35_us,
            },
        };
        line.max(self.late_hold_until_us)
    }

    /// Time for the rest of a frame whose first bytes came (then it is dropped).
    fn settle_us(&self) -> u64 {
        match self.link {
            Link::Serial(t) => t.t35_us,
            Link::Stream => 2_000,
        }
    }

    /// Begin a transaction at `now_us`: encodes the request into `out` and returns its
    /// length. The caller writes those bytes to the wire right away.
    pub fn start(
        &mut self,
        req: &Request,
        now_us: u64,
        out: &mut [u8; MAX_FRAME],
    ) -> Result<usize, ModbusError> {
        if !self.is_idle() {
            return Err(ModbusError::Busy);
        }
        if now_us < self.ready_at() {
            return Err(ModbusError::BusNotIdle);
        }
        let n = req.encode(out)?;
        let window = LATE_HOLD_TIMEOUTS * self.response_timeout_us;
        if self.late_pending > 0
            && (req.slave() != self.late_slave
                || (self.late_hold_until_us > 0 && now_us >= self.late_hold_until_us)
                || (self.late_hold_until_us == 0
                    && now_us >= self.late_since_us.saturating_add(window)))
        {
            // Another slave's reply cannot be taken for this one (address check), and
            // a reply later than the hold is not expected.
            self.late_pending = 0;
        }
        if self.late_pending == 0 {
            self.late_hold_until_us = 0;
        }
        // Anything still buffered belongs to an earlier, finished transaction.
        self.rx_len = 0;
        self.last_crc_error = None;
        self.last_other_error = None;
        let tx_time = match self.link {
            Link::Serial(t) => t.char_us * n as u64,
            Link::Stream => 0,
        };
        self.tx_end_us = now_us + tx_time;
        self.requests_sent = true;
        self.stats.requests += 1;
        if req.expects_response() {
            self.state = State::Awaiting {
                req: *req,
                deadline_us: self.tx_end_us + self.response_timeout_us,
            };
        }
        Ok(n)
    }

    /// Feed received bytes. Returns the outcome once the transaction ends.
    pub fn feed(&mut self, bytes: &[u8], now_us: u64) -> Option<Result<Response, ModbusError>> {
        let State::Awaiting { req, .. } = self.state else {
            // Nobody asked: bytes on an idle bus are noise, or the late reply held for.
            self.stats.noise_bytes += bytes.len() as u64;
            self.last_rx_us = Some(now_us);
            if self.late_pending > 0 && self.late_hold_until_us > now_us {
                self.late_pending -= 1;
                self.stats.late_replies += 1;
                if self.late_pending == 0 {
                    self.late_hold_until_us = now_us + self.settle_us();
                }
            }
            return None;
        };
        if let (Link::Serial(t), Some(last)) = (self.link, self.last_rx_us)
            && self.frame_pending()
            && now_us.saturating_sub(last) > t.t35_us
        {
            // A silence ended the previous partial frame: judge it before new bytes.
            if let Some(done) = self.finish_on_silence() {
                self.last_rx_us = Some(now_us);
                self.stats.noise_bytes += bytes.len() as u64;
                return Some(done);
            }
        }
        self.last_rx_us = Some(now_us);
        for (i, &b) in bytes.iter().enumerate() {
            if self.rx_len == MAX_FRAME {
                self.discard(1);
            }
            self.rx[self.rx_len] = b;
            self.rx_len += 1;
            if let Some(done) = self.scan(&req) {
                self.state = State::Idle;
                let rest = bytes.len() - (i + 1);
                if self.late_pending > 0 {
                    if rest > 0 {
                        // the other reply came in the same chunk
                        self.late_pending -= 1;
                        self.stats.late_replies += 1;
                    }
                    if self.late_pending > 0 {
                        self.late_hold_until_us =
                            now_us + LATE_HOLD_TIMEOUTS * self.response_timeout_us;
                    }
                }
                // Bytes after the accepted frame in this chunk are noise.
                self.stats.noise_bytes += rest as u64;
                return Some(done);
            }
        }
        None
    }

    /// Check the response timeout (and, on a serial line, the end-of-frame silence).
    pub fn poll(&mut self, now_us: u64) -> Option<Result<Response, ModbusError>> {
        let State::Awaiting { deadline_us, .. } = self.state else {
            return None;
        };
        if let (Link::Serial(t), Some(last)) = (self.link, self.last_rx_us)
            && self.frame_pending()
            && now_us.saturating_sub(last) > t.t35_us
            && let Some(done) = self.finish_on_silence()
        {
            return Some(done);
        }
        if now_us >= deadline_us {
            let slave = match self.state {
                State::Awaiting { req, .. } => req.slave(),
                State::Idle => 0,
            };
            let r = self.finish_timeout();
            if matches!(r, Err(ModbusError::Timeout | ModbusError::Truncated { .. })) {
                if self.late_pending > 0 && self.late_slave == slave {
                    self.late_pending = self.late_pending.saturating_add(1);
                } else {
                    self.late_pending = 1;
                    self.late_slave = slave;
                }
                self.late_since_us = now_us;
            }
            return Some(r);
        }
        None
    }

    /// Deadline of the outstanding request, if any.
    pub fn deadline(&self) -> Option<u64> {
        match self.state {
            State::Awaiting { deadline_us, .. } => Some(deadline_us),
            State::Idle => None,
        }
    }

    /// Abandon the outstanding transaction (link lost).
    pub fn abort(&mut self) {
        self.state = State::Idle;
        self.rx_len = 0;
    }

    /// Bytes or a rejected candidate frame are waiting to be judged at a silence.
    fn frame_pending(&self) -> bool {
        self.rx_len > 0 || self.last_crc_error.is_some() || self.last_other_error.is_some()
    }

    fn discard(&mut self, n: usize) {
        let n = n.min(self.rx_len);
        self.rx.copy_within(n..self.rx_len, 0);
        self.rx_len -= n;
        self.stats.noise_bytes += n as u64;
    }

    /// Look for the response to `req` at the start of the buffer, dropping bytes that
    /// cannot begin it.
    fn scan(&mut self, req: &Request) -> Option<Result<Response, ModbusError>> {
        loop {
            if self.rx_len < 2 {
                if self.rx_len == 1 && self.rx[0] != req.slave() {
                    self.discard(1);
                }
                return None;
            }
            let (a, f) = (self.rx[0], self.rx[1]);
            if a != req.slave() || (f != req.function() && f != req.function() | 0x80) {
                self.discard(1);
                continue;
            }
            let need = if f & 0x80 != 0 { 5 } else { req.response_len() };
            if self.rx_len < need {
                return None;
            }
            match decode_response(req, &self.rx[..need]) {
                Ok(r) => {
                    self.stats.responses_ok += 1;
                    self.rx_len = 0;
                    return Some(Ok(r));
                }
                Err(e @ ModbusError::Exception { .. }) => {
                    self.stats.exceptions += 1;
                    self.rx_len = 0;
                    return Some(Err(e));
                }
                Err(e @ ModbusError::BadCrc { .. }) => {
                    // Maybe corruption, maybe a noise byte that looked like our
                    // address: remember and keep looking one byte on.
                    self.last_crc_error = Some(e);
                    self.discard(1);
                }
                Err(e) => {
                    self.last_other_error = Some(e);
                    self.discard(1);
                }
            }
        }
    }

    fn finish_on_silence(&mut self) -> Option<Result<Response, ModbusError>> {
        // Serial line: the frame ended. If it held a CRC failure, report it now.
        let got = self.rx_len;
        self.discard(got);
        let err = self.last_crc_error.take().or(self.last_other_error.take());
        match err {
            Some(e) => {
                self.count_error(&e);
                self.state = State::Idle;
                Some(Err(e))
            }
            None => None,
        }
    }

    fn finish_timeout(&mut self) -> Result<Response, ModbusError> {
        self.state = State::Idle;
        let partial = self.rx_len;
        self.discard(partial);
        let e = self
            .last_crc_error
            .take()
            .or(self.last_other_error.take())
            .unwrap_or(if partial > 0 {
                ModbusError::Truncated { got: partial }
            } else {
                ModbusError::Timeout
            });
        self.count_error(&e);
        Err(e)
    }

    fn count_error(&mut self, e: &ModbusError) {
        match e {
            ModbusError::BadCrc { .. } => self.stats.crc_errors += 1,
            ModbusError::Timeout => self.stats.timeouts += 1,
            _ => self.stats.malformed += 1,
        }
    }
}

/// A request as a slave sees it.
// Fixed-size on purpose: no allocation per transaction.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlaveRequest {
    ReadHolding {
        slave: u8,
        start: u16,
        count: u16,
    },
    WriteSingle {
        slave: u8,
        addr: u16,
        value: u16,
    },
    WriteMultiple {
        slave: u8,
        start: u16,
        count: u16,
        values: [u16; MAX_WRITE],
    },
    /// A CRC-valid frame with a function this slave does not implement.
    Unsupported {
        slave: u8,
        function: u8,
    },
    /// FC03/FC16 with a quantity or byte count outside the spec (exception 03).
    BadQuantity {
        slave: u8,
        function: u8,
    },
}

impl SlaveRequest {
    pub fn slave(&self) -> u8 {
        match *self {
            Self::ReadHolding { slave, .. }
            | Self::WriteSingle { slave, .. }
            | Self::WriteMultiple { slave, .. }
            | Self::Unsupported { slave, .. }
            | Self::BadQuantity { slave, .. } => slave,
        }
    }

    pub fn function(&self) -> u8 {
        match *self {
            Self::ReadHolding { .. } => FC_READ_HOLDING,
            Self::WriteSingle { .. } => FC_WRITE_SINGLE,
            Self::WriteMultiple { .. } => FC_WRITE_MULTIPLE,
            Self::Unsupported { function, .. } | Self::BadQuantity { function, .. } => function,
        }
    }
}

/// Counters of the slave codec.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SlaveStats {
    pub frames: u64,
    pub crc_errors: u64,
    pub noise_bytes: u64,
}

/// Slave-side request framer: finds requests in a byte stream by function-code
/// length and CRC, resynchronising past noise one byte at a time.
#[derive(Debug, Clone)]
pub struct SlaveCodec {
    rx: [u8; MAX_FRAME],
    rx_len: usize,
    last_rx_us: Option<u64>,
    timing: Option<RtuTiming>,
    pub stats: SlaveStats,
}

impl SlaveCodec {
    /// `timing`: Some on a serial line (a silence drops a partial frame), None on a
    /// stream.
    pub fn new(timing: Option<RtuTiming>) -> Self {
        Self {
            rx: [0; MAX_FRAME],
            rx_len: 0,
            last_rx_us: None,
            timing,
            stats: SlaveStats::default(),
        }
    }

    /// Push one byte; returns a request when one completes.
    pub fn push(&mut self, b: u8, now_us: u64) -> Option<SlaveRequest> {
        if let (Some(t), Some(last)) = (self.timing, self.last_rx_us)
            && self.rx_len > 0
            && now_us.saturating_sub(last) > t.t35_us
        {
            self.drop_front(self.rx_len);
        }
        self.last_rx_us = Some(now_us);
        if self.rx_len == MAX_FRAME {
            self.drop_front(1);
        }
        self.rx[self.rx_len] = b;
        self.rx_len += 1;
        self.scan()
    }

    fn drop_front(&mut self, n: usize) {
        let n = n.min(self.rx_len);
        self.rx.copy_within(n..self.rx_len, 0);
        self.rx_len -= n;
        self.stats.noise_bytes += n as u64;
    }

    fn take(&mut self, n: usize) {
        self.rx.copy_within(n..self.rx_len, 0);
        self.rx_len -= n;
        self.stats.frames += 1;
    }

    /// A CRC-valid FC03/FC06 request starts somewhere after byte 0.
    fn known_request_after_start(&self) -> bool {
        (1..self.rx_len.saturating_sub(7)).any(|i| {
            let f = &self.rx[i..i + 8];
            matches!(f[1], FC_READ_HOLDING | FC_WRITE_SINGLE)
                && crc16(&f[..6]) == u16::from_le_bytes([f[6], f[7]])
        })
    }

    fn scan(&mut self) -> Option<SlaveRequest> {
        loop {
            if self.rx_len < 2 {
                return None;
            }
            let slave = self.rx[0];
            let function = self.rx[1];
            if slave > 247 {
                self.drop_front(1);
                continue;
            }
            let need = match function {
                FC_READ_HOLDING | FC_WRITE_SINGLE => 8,
                FC_WRITE_MULTIPLE => {
                    if self.rx_len < 7 {
                        return None;
                    }
                    9 + self.rx[6] as usize
                }
                _ => {
                    // Unknown function: its length is unknown, so accept the shortest
                    // CRC-valid prefix (how a silence-less stream can still answer
                    // exception 01).
                    // One running CRC over the prefixes keeps this linear per byte.
                    let mut crc = crc16(&self.rx[..2]);
                    for n in 4..=self.rx_len {
                        if crc == u16::from_le_bytes([self.rx[n - 2], self.rx[n - 1]]) {
                            self.take(n);
                            return Some(SlaveRequest::Unsupported { slave, function });
                        }
                        crc = crc16_update(crc, self.rx[n - 2]);
                    }
                    // Noise that merely looks like a frame start must not hold back a
                    // valid request queued behind it.
                    if self.rx_len >= MAX_FRAME || self.known_request_after_start() {
                        self.drop_front(1);
                        continue;
                    }
                    return None;
                }
            };
            if need > MAX_FRAME {
                self.drop_front(1);
                continue;
            }
            if self.rx_len < need {
                return None;
            }
            let frame = &self.rx[..need];
            if crc16(&frame[..need - 2]) != crc_in_frame(frame).unwrap_or(0) {
                self.stats.crc_errors += 1;
                self.drop_front(1);
                continue;
            }
            let be = |i: usize| u16::from_be_bytes([frame[i], frame[i + 1]]);
            let req = match function {
                FC_READ_HOLDING => {
                    let count = be(4);
                    if count == 0 || count > MAX_READ {
                        SlaveRequest::BadQuantity { slave, function }
                    } else {
                        SlaveRequest::ReadHolding {
                            slave,
                            start: be(2),
                            count,
                        }
                    }
                }
                FC_WRITE_SINGLE => SlaveRequest::WriteSingle {
                    slave,
                    addr: be(2),
                    value: be(4),
                },
                _ => {
                    let count = be(4);
                    let bc = frame[6] as usize;
                    if count == 0 || count as usize > MAX_WRITE || bc != 2 * count as usize {
                        SlaveRequest::BadQuantity { slave, function }
                    } else {
                        let mut values = [0u16; MAX_WRITE];
                        for (i, v) in values[..count as usize].iter_mut().enumerate() {
                            *v = be(7 + 2 * i);
                        }
                        SlaveRequest::WriteMultiple {
                            slave,
                            start: be(2),
                            count,
                            values,
                        }
                    }
                }
            };
            self.take(need);
            return Some(req);
        }
    }
}

/// Register storage a slave answers from. Errors become exception responses.
pub trait RegisterBank {
    fn read(&mut self, addr: u16) -> Result<u16, ExceptionCode>;
    fn write(&mut self, addr: u16, value: u16) -> Result<(), ExceptionCode>;
}

/// Encode an exception response.
pub fn encode_exception(
    slave: u8,
    function: u8,
    code: ExceptionCode,
    out: &mut [u8; MAX_FRAME],
) -> usize {
    out[0] = slave;
    out[1] = function | 0x80;
    out[2] = code.0;
    let crc = crc16(&out[..3]);
    out[3..5].copy_from_slice(&crc.to_le_bytes());
    5
}

/// Execute `req` against `bank` and encode the response into `out`. Returns the
/// response length (0 for a broadcast, which is never answered).
pub fn serve(req: &SlaveRequest, bank: &mut dyn RegisterBank, out: &mut [u8; MAX_FRAME]) -> usize {
    let slave = req.slave();
    let function = req.function();
    let result: Result<usize, ExceptionCode> = match *req {
        SlaveRequest::ReadHolding { start, count, .. } => (|| {
            if u32::from(start) + u32::from(count) > 0x1_0000 {
                return Err(ExceptionCode::ILLEGAL_DATA_ADDRESS);
            }
            out[2] = (count * 2) as u8;
            for i in 0..count {
                let v = bank.read(start + i)?;
                let o = 3 + 2 * i as usize;
                out[o..o + 2].copy_from_slice(&v.to_be_bytes());
            }
            Ok(3 + 2 * count as usize)
        })(),
        SlaveRequest::WriteSingle { addr, value, .. } => bank.write(addr, value).map(|()| {
            out[2..4].copy_from_slice(&addr.to_be_bytes());
            out[4..6].copy_from_slice(&value.to_be_bytes());
            6
        }),
        SlaveRequest::WriteMultiple {
            start,
            count,
            values,
            ..
        } => (|| {
            if u32::from(start) + u32::from(count) > 0x1_0000 {
                return Err(ExceptionCode::ILLEGAL_DATA_ADDRESS);
            }
            for (i, v) in values[..count as usize].iter().enumerate() {
                bank.write(start + i as u16, *v)?;
            }
            out[2..4].copy_from_slice(&start.to_be_bytes());
            out[4..6].copy_from_slice(&count.to_be_bytes());
            Ok(6)
        })(),
        SlaveRequest::Unsupported { .. } => Err(ExceptionCode::ILLEGAL_FUNCTION),
        SlaveRequest::BadQuantity { .. } => Err(ExceptionCode::ILLEGAL_DATA_VALUE),
    };
    if slave == 0 {
        return 0;
    }
    match result {
        Ok(n) => {
            out[0] = slave;
            out[1] = function;
            let crc = crc16(&out[..n]);
            out[n..n + 2].copy_from_slice(&crc.to_le_bytes());
            n + 2
        }
        Err(code) => encode_exception(slave, function, code, out),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(hex: &str) -> Vec<u8> {
        hex.split_whitespace()
            .map(|h| u8::from_str_radix(h, 16).unwrap())
            .collect()
    }

    #[test]
    fn crc_spec_vectors() {
        // Read 10 holding registers from 0 of slave 1: a widely published vector.
        let f = frame("01 03 00 00 00 0A C5 CD");
        assert_eq!(crc16(&f[..6]), 0xCDC5);
        // Modbus over Serial Line V1.02, 6.2.2 example: 02 07 -> CRC 0x1241 (41 12).
        assert_eq!(crc16(&[0x02, 0x07]), 0x1241);
        // Check value of CRC-16/MODBUS over "123456789".
        assert_eq!(crc16(b"123456789"), 0x4B37);
    }

    #[test]
    fn encode_read_matches_vector() {
        let mut out = [0; MAX_FRAME];
        let n = Request::ReadHolding {
            slave: 1,
            start: 0,
            count: 10,
        }
        .encode(&mut out)
        .unwrap();
        assert_eq!(&out[..n], &frame("01 03 00 00 00 0A C5 CD")[..]);
    }

    #[test]
    fn encode_write_single_and_multiple() {
        let mut out = [0; MAX_FRAME];
        let n = Request::WriteSingle {
            slave: 1,
            addr: 0x2000,
            value: 1,
        }
        .encode(&mut out)
        .unwrap();
        let f = &out[..n];
        assert_eq!(&f[..6], &[1, 6, 0x20, 0, 0, 1]);
        assert_eq!(crc16(&f[..6]).to_le_bytes(), [f[6], f[7]]);
        let n = Request::write_multiple(0x11, 0x0001, &[0x000A, 0x0102])
            .unwrap()
            .encode(&mut out)
            .unwrap();
        // Application protocol spec 6.12 example PDU: 10 00 01 00 02 04 00 0A 01 02.
        assert_eq!(
            &out[..n - 2],
            &frame("11 10 00 01 00 02 04 00 0A 01 02")[..]
        );
    }

    #[test]
    fn decode_read_response_spec_example() {
        // Spec 6.3: registers 108..110 = 0x022B, 0x0000, 0x0064.
        let req = Request::ReadHolding {
            slave: 0x11,
            start: 0x006B,
            count: 3,
        };
        let mut f = frame("11 03 06 02 2B 00 00 00 64");
        let crc = crc16(&f);
        f.extend_from_slice(&crc.to_le_bytes());
        let r = decode_response(&req, &f).unwrap();
        assert_eq!(r.registers(), &[0x022B, 0, 0x0064]);
    }

    #[test]
    fn bad_crc_reports_both() {
        let req = Request::ReadHolding {
            slave: 1,
            start: 0,
            count: 10,
        };
        let mut f = frame("01 03 14 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00");
        let crc = crc16(&f);
        f.extend_from_slice(&(crc ^ 0x0100).to_le_bytes());
        assert_eq!(
            decode_response(&req, &f),
            Err(ModbusError::BadCrc {
                expected: crc,
                got: crc ^ 0x0100
            })
        );
    }

    #[test]
    fn exception_reported_with_code() {
        let req = Request::ReadHolding {
            slave: 0x0A,
            start: 0x2000,
            count: 1,
        };
        let mut out = [0; MAX_FRAME];
        let n = encode_exception(0x0A, 3, ExceptionCode::ILLEGAL_DATA_ADDRESS, &mut out);
        assert_eq!(&out[..3], &[0x0A, 0x83, 0x02]);
        assert_eq!(
            decode_response(&req, &out[..n]),
            Err(ModbusError::Exception {
                slave: 0x0A,
                function: 3,
                code: ExceptionCode(2)
            })
        );
    }

    #[test]
    fn timing_per_spec() {
        let t = RtuTiming::for_baud(9600).unwrap();
        // 11 bits at 9600 baud = 1145.8 us; 3.5 chars = 4010 us.
        assert_eq!(t.char_us, 1146);
        assert_eq!(t.t35_us, 4011);
        let t = RtuTiming::for_baud(115_200).unwrap();
        assert_eq!(t.t35_us, 1750);
        assert_eq!(t.t15_us, 750);
        assert!(RtuTiming::for_baud(0).is_err());
    }

    fn respond(req: &Request, regs: &[u16]) -> Vec<u8> {
        struct Bank<'a>(&'a [u16]);
        impl RegisterBank for Bank<'_> {
            fn read(&mut self, a: u16) -> Result<u16, ExceptionCode> {
                self.0
                    .get(a as usize)
                    .copied()
                    .ok_or(ExceptionCode::ILLEGAL_DATA_ADDRESS)
            }
            fn write(&mut self, _: u16, _: u16) -> Result<(), ExceptionCode> {
                Ok(())
            }
        }
        let mut out = [0; MAX_FRAME];
        let mut tx = [0; MAX_FRAME];
        let n = req.encode(&mut tx).unwrap();
        let mut codec = SlaveCodec::new(None);
        let mut got = None;
        for &b in &tx[..n] {
            got = codec.push(b, 0).or(got);
        }
        let m = serve(&got.unwrap(), &mut Bank(regs), &mut out);
        out[..m].to_vec()
    }

    #[test]
    fn master_resyncs_past_noise_and_counts_it() {
        let mut m = Master::new(Link::Stream, 100_000);
        let req = Request::ReadHolding {
            slave: 3,
            start: 1,
            count: 2,
        };
        let mut tx = [0; MAX_FRAME];
        m.start(&req, 0, &mut tx).unwrap();
        let mut wire = vec![0xFF, 0x03, 0x00, 0x03];
        wire.extend(respond(&req, &[10, 20, 30]));
        let r = m.feed(&wire, 10).unwrap().unwrap();
        assert_eq!(r.registers(), &[20, 30]);
        assert_eq!(m.stats.noise_bytes, 4);
    }

    #[test]
    fn master_times_out_and_reports_crc_at_silence() {
        let t = RtuTiming::for_baud(19_200).unwrap();
        let mut m = Master::new(Link::Serial(t), 50_000);
        let req = Request::ReadHolding {
            slave: 1,
            start: 0,
            count: 1,
        };
        let mut tx = [0; MAX_FRAME];
        let n = m.start(&req, 0, &mut tx).unwrap();
        assert!(m.poll(n as u64 * t.char_us + 49_000).is_none());
        assert_eq!(
            m.poll(n as u64 * t.char_us + 50_000),
            Some(Err(ModbusError::Timeout))
        );
        assert_eq!(m.stats.timeouts, 1);
        // Next request must wait t3.5 after the end of the previous activity.
        assert_eq!(
            m.start(&req, m.ready_at() - 1, &mut tx),
            Err(ModbusError::BusNotIdle)
        );
        let t0 = m.ready_at();
        m.start(&req, t0, &mut tx).unwrap();
        let mut resp = respond(&req, &[7]);
        let last = resp.len() - 1;
        resp[last] ^= 0x55;
        assert!(m.feed(&resp, t0 + 10_000).is_none());
        let r = m.poll(t0 + 10_000 + t.t35_us + 1).unwrap();
        assert!(matches!(r, Err(ModbusError::BadCrc { .. })), "{r:?}");
        assert_eq!(m.stats.crc_errors, 1);
    }

    fn read(slave: u8, start: u16) -> Request {
        Request::ReadHolding {
            slave,
            start,
            count: 1,
        }
    }

    #[test]
    fn a_late_reply_is_not_taken_for_the_next_request() {
        const T: u64 = 100_000;
        let mut m = Master::new(Link::Stream, T);
        let mut tx = [0; MAX_FRAME];
        let (status, fault) = (read(1, 0), read(1, 2));
        let regs = [7, 0, 0];
        m.start(&status, 0, &mut tx).unwrap();
        assert_eq!(m.poll(T), Some(Err(ModbusError::Timeout)));
        // Retry; the first request's reply comes late (120 ms) and answers it.
        m.start(&status, T, &mut tx).unwrap();
        let r = m.feed(&respond(&status, &regs), 120_000).unwrap().unwrap();
        assert_eq!(r.registers(), &[7]);
        // The retry's own reply is still coming: the bus is held for it ...
        assert_eq!(
            m.start(&fault, 121_000, &mut tx),
            Err(ModbusError::BusNotIdle)
        );
        // ... it comes, is dropped, and the next request gets its own reply: 0, not
        // the status word 7 (which would read as drive fault 7).
        assert!(m.feed(&respond(&status, &regs), 220_000).is_none());
        assert_eq!(m.stats.late_replies, 1);
        let t = m.ready_at();
        assert!((220_000..=225_000).contains(&t), "{t}");
        m.start(&fault, t, &mut tx).unwrap();
        let r = m.feed(&respond(&fault, &regs), t + 5_000).unwrap().unwrap();
        assert_eq!(r.registers(), &[0]);
    }

    #[test]
    fn a_lost_request_holds_the_bus_at_most_two_timeouts() {
        const T: u64 = 100_000;
        let mut m = Master::new(Link::Stream, T);
        let mut tx = [0; MAX_FRAME];
        let (a, b) = (read(1, 0), read(1, 1));
        m.start(&a, 0, &mut tx).unwrap();
        assert_eq!(m.poll(T), Some(Err(ModbusError::Timeout)));
        m.start(&a, T, &mut tx).unwrap();
        m.feed(&respond(&a, &[1, 2]), T + 5_000).unwrap().unwrap();
        assert_eq!(m.ready_at(), T + 5_000 + 2 * T);
        // No second reply: the hold ends, and then the bus is free again for good.
        m.start(&b, T + 5_000 + 2 * T, &mut tx).unwrap();
        m.feed(&respond(&b, &[1, 2]), 310_000).unwrap().unwrap();
        assert!(m.ready_at() <= 310_000, "{}", m.ready_at());
        assert_eq!(m.stats.late_replies, 0);
    }

    #[test]
    fn timeouts_of_a_dead_slave_do_not_hold_the_bus_for_the_others() {
        const T: u64 = 100_000;
        let mut m = Master::new(Link::Stream, T);
        let mut tx = [0; MAX_FRAME];
        let dead = read(1, 0);
        let mut now = 0;
        for _ in 0..3 {
            m.start(&dead, now, &mut tx).unwrap();
            now += T;
            assert_eq!(m.poll(now), Some(Err(ModbusError::Timeout)));
        }
        let other = read(2, 0);
        m.start(&other, now, &mut tx).unwrap();
        m.feed(&respond(&other, &[5]), now + 3_000)
            .unwrap()
            .unwrap();
        assert_eq!(m.ready_at(), now);
        // The same slave answering its next request long after: no hold either.
        now += 1_000_000;
        m.start(&dead, now, &mut tx).unwrap();
        m.feed(&respond(&dead, &[5]), now + 3_000).unwrap().unwrap();
        assert_eq!(m.ready_at(), now);
    }

    #[test]
    fn write_echo_mismatch_is_rejected() {
        let req = Request::WriteSingle {
            slave: 1,
            addr: 0x2001,
            value: 5000,
        };
        let other = Request::WriteSingle {
            slave: 1,
            addr: 0x2001,
            value: 4000,
        };
        let resp = respond(&other, &[]);
        assert_eq!(decode_response(&req, &resp), Err(ModbusError::EchoMismatch));
    }

    #[test]
    fn slave_answers_unknown_function_with_exception_01() {
        let mut f = vec![5u8, 0x2B, 0x0E, 0x01, 0x00];
        let crc = crc16(&f);
        f.extend_from_slice(&crc.to_le_bytes());
        let mut c = SlaveCodec::new(None);
        let mut got = None;
        for &b in &f {
            got = c.push(b, 0).or(got);
        }
        assert_eq!(
            got,
            Some(SlaveRequest::Unsupported {
                slave: 5,
                function: 0x2B
            })
        );
    }
}
