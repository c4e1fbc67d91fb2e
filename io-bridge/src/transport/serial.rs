//! Serial ports: settings (baud, parity, stop bits) and the raw-mode link.

use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;

use super::{Link, ReadOutcome, TransportError, fd_read, fd_write_all};

/// Parity of a serial line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Parity {
    None,
    Even,
    Odd,
}

/// Validated serial line settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SerialSettings {
    pub path: PathBuf,
    pub baud: u32,
    /// 7 or 8.
    pub data_bits: u8,
    pub parity: Parity,
    /// 1 or 2.
    pub stop_bits: u8,
}

impl SerialSettings {
    /// 8N1 at `baud`.
    pub fn new(path: impl Into<PathBuf>, baud: u32) -> Self {
        Self {
            path: path.into(),
            baud,
            data_bits: 8,
            parity: Parity::None,
            stop_bits: 1,
        }
    }

    /// Time on the wire of one character (start + data + parity + stop bits).
    /// Modbus RTU derives its 3.5-character silence from this.
    pub fn char_time(&self) -> Duration {
        let bits = 1
            + u32::from(self.data_bits)
            + u32::from(self.parity != Parity::None)
            + u32::from(self.stop_bits);
        Duration::from_nanos(u64::from(bits) * 1_000_000_000 / u64::from(self.baud.max(1)))
    }
}

/// An open serial port (or the slave side of a pty), raw mode, exclusive.
pub struct SerialLink {
    port: serialport::TTYPort,
    name: String,
}

impl SerialLink {
    pub fn open(settings: &SerialSettings) -> Result<Self, TransportError> {
        let path = settings.path.to_string_lossy().into_owned();
        let err = |source| TransportError::SerialOpen {
            path: path.clone(),
            source,
        };
        let port = serialport::new(path.clone(), settings.baud)
            .data_bits(match settings.data_bits {
                7 => serialport::DataBits::Seven,
                _ => serialport::DataBits::Eight,
            })
            .parity(match settings.parity {
                Parity::None => serialport::Parity::None,
                Parity::Even => serialport::Parity::Even,
                Parity::Odd => serialport::Parity::Odd,
            })
            .stop_bits(match settings.stop_bits {
                2 => serialport::StopBits::Two,
                _ => serialport::StopBits::One,
            })
            .flow_control(serialport::FlowControl::None)
            // We poll ourselves; the port's own wait must not add to it.
            .timeout(Duration::ZERO)
            .open_native()
            .map_err(err)?;
        Ok(Self {
            port,
            name: format!("serial {path}"),
        })
    }
}

impl Link for SerialLink {
    fn read_timeout(
        &mut self,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<ReadOutcome, TransportError> {
        fd_read(&mut self.port, buf, timeout)
    }
    fn write_all_timeout(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        fd_write_all(&mut self.port, data, timeout)
    }
    fn is_connected(&self) -> bool {
        true
    }
    fn describe(&self) -> String {
        self.name.clone()
    }
}
