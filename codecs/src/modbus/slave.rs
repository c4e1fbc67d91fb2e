//! The Modbus RTU slave side, used by the device emulators: a codec that frames
//! requests out of a byte stream, and [`serve`] over a [`RegisterBank`].

use super::*;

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
