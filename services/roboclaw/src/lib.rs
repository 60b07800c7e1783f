//! RoboClaw packet serial, as the Basicmicro RoboClaw user manual gives it ("Packet Serial",
//! "CRC16 Checksum Calculation", the command pages): the framing only, pure (no I/O, no
//! allocation), for a drive loop that writes a request and reads its reply within a deadline.
//!
//! - A request is `[address, command, data..., CRC16 (2 bytes)]`; a read request is `[address,
//!   command]` alone, and its reply `[data..., CRC16]`, the CRC taken over the address and
//!   command sent and the data received. A write is acknowledged with the single byte `0xFF`
//!   (no CRC); an invalid packet gets no answer at all.
//! - Values are big-endian (most significant byte first).
//! - The CRC is CRC-16 with polynomial 0x1021, initial value 0, no reflection, no final XOR (the
//!   manual's C routine; CRC-16/XMODEM in the catalogues, check value 0x31C3).
//! - RoboClaw drops a packet whose bytes come more than 10 ms apart; packet serial addresses are
//!   0x80 to 0x87.

/// The acknowledgement of a write command.
pub const ACK: u8 = 0xFF;

/// The lowest and highest packet serial address.
pub const ADDRESSES: core::ops::RangeInclusive<u8> = 0x80..=0x87;

/// The commands this stack uses (numbers from the manual).
pub mod command {
    /// Set Serial Timeout: `[value]`, 100 ms units (0 to 25.5 s; 0: off); both motors stop when
    /// no valid packet came for that long.
    pub const SET_SERIAL_TIMEOUT: u8 = 14;
    /// Read Serial Timeout: reply `[value]`.
    pub const READ_SERIAL_TIMEOUT: u8 = 15;
    /// Read Quadrature Encoder Count M1: reply `[count (4), status]`.
    pub const READ_ENCODER_M1: u8 = 16;
    /// Read Quadrature Encoder Count M2: reply `[count (4), status]`.
    pub const READ_ENCODER_M2: u8 = 17;
    /// Read Encoder Speed M1: reply `[speed (4), status]`, encoder counts per second (signed
    /// 32-bit), the status byte's bit 0 the direction (1 backwards).
    pub const READ_SPEED_M1: u8 = 18;
    /// Read Encoder Speed M2: reply `[speed (4), status]`.
    pub const READ_SPEED_M2: u8 = 19;
    /// Read Main Battery Voltage Level: reply `[value (2)]`, tenths of a volt.
    pub const READ_MAIN_BATTERY: u8 = 24;
    /// Drive M1 / M2 With Signed Duty Cycle: `[duty M1 (2), duty M2 (2)]`, -32768 to 32767
    /// (+-100 %).
    pub const DRIVE_DUTY_M1_M2: u8 = 34;
    /// Read Status: reply `[status, CRC]`, the status 2 bytes in the older manuals' table and 4
    /// in the newer ones' (see [`super::status`]).
    pub const READ_STATUS: u8 = 90;
}

/// Command 90's status word. The manual has two tables: the older firmware's 16-bit word and
/// the newer firmware's 32-bit one, with different bits; a drive reads the one its RoboClaw
/// sends (`[drive.roboclaw] status_bits`). Only the **error** bits stop the robot (warnings do
/// not); their names are the manual's.
pub mod status {
    /// The error bits of the 16-bit table and their names.
    pub const ERRORS_16: [(u32, &str); 8] = [
        (0x0004, "E-Stop"),
        (0x0008, "Temperature Error"),
        (0x0010, "Temperature2 Error"),
        (0x0020, "Main Battery High Error"),
        (0x0040, "Logic Battery High Error"),
        (0x0080, "Logic Battery Low Error"),
        (0x0100, "M1 Driver Fault"),
        (0x0200, "M2 Driver Fault"),
    ];

    /// The error bits of the 32-bit table and their names.
    pub const ERRORS_32: [(u32, &str); 14] = [
        (0x0001, "E-Stop"),
        (0x0002, "Temperature Error"),
        (0x0004, "Temperature 2 Error"),
        (0x0008, "Main Voltage High Error"),
        (0x0010, "Logic Voltage High Error"),
        (0x0020, "Logic Voltage Low Error"),
        (0x0040, "M1 Driver Fault Error"),
        (0x0080, "M2 Driver Fault Error"),
        (0x0100, "M1 Speed Error"),
        (0x0200, "M2 Speed Error"),
        (0x0400, "M1 Position Error"),
        (0x0800, "M2 Position Error"),
        (0x1000, "M1 Current Error"),
        (0x2000, "M2 Current Error"),
    ];

    /// The error bits set in a `bits`-bit status word (16 or 32), warnings left out.
    pub fn errors(bits: u8, word: u32) -> u32 {
        table(bits)
            .iter()
            .filter(|(mask, _)| word & mask != 0)
            .fold(0, |all, (mask, _)| all | mask)
    }

    /// The manual's name of the first error bit set in `errors`.
    pub fn reason(bits: u8, errors: u32) -> &'static str {
        table(bits)
            .iter()
            .find(|(mask, _)| errors & mask != 0)
            .map_or("status error", |(_, name)| name)
    }

    fn table(bits: u8) -> &'static [(u32, &'static str)] {
        if bits == 16 { &ERRORS_16 } else { &ERRORS_32 }
    }
}

/// Largest request this crate builds, bytes.
pub const MAX_REQUEST: usize = 8;

/// CRC-16 of the manual (polynomial 0x1021, initial 0) over `bytes`, continuing from `crc`.
pub const fn crc16_update(mut crc: u16, bytes: &[u8]) -> u16 {
    let mut i = 0;
    while i < bytes.len() {
        crc ^= (bytes[i] as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
            bit += 1;
        }
        i += 1;
    }
    crc
}

/// CRC-16 of the manual over `bytes`.
pub const fn crc16(bytes: &[u8]) -> u16 {
    crc16_update(0, bytes)
}

/// A request to send, in a fixed buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Request {
    bytes: [u8; MAX_REQUEST],
    len: usize,
}

impl Request {
    /// The bytes to write.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    /// A write: `[address, command, data..., CRC]`.
    fn write(address: u8, command: u8, data: &[u8]) -> Self {
        let mut bytes = [0; MAX_REQUEST];
        bytes[0] = address;
        bytes[1] = command;
        bytes[2..2 + data.len()].copy_from_slice(data);
        let len = 2 + data.len();
        let crc = crc16(&bytes[..len]);
        bytes[len..len + 2].copy_from_slice(&crc.to_be_bytes());
        Self {
            bytes,
            len: len + 2,
        }
    }

    /// A read: `[address, command]`.
    pub fn read(address: u8, command: u8) -> Self {
        let mut bytes = [0; MAX_REQUEST];
        bytes[0] = address;
        bytes[1] = command;
        Self { bytes, len: 2 }
    }

    /// Command 34: both motors at signed duty `[m1, m2]` (-32768 to 32767).
    pub fn drive_duty(address: u8, duty: [i16; 2]) -> Self {
        let [a, b] = duty[0].to_be_bytes();
        let [c, d] = duty[1].to_be_bytes();
        Self::write(address, command::DRIVE_DUTY_M1_M2, &[a, b, c, d])
    }

    /// Command 14: the serial timeout, in 100 ms units (0: off).
    pub fn set_serial_timeout(address: u8, tenths_s: u8) -> Self {
        Self::write(address, command::SET_SERIAL_TIMEOUT, &[tenths_s])
    }
}

/// Why a reply was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReplyError {
    /// Fewer bytes than the command's reply has (a reply cut short, or none before the deadline).
    #[error("reply to command {command} too short: {got} of {expected} bytes")]
    Short {
        /// The command answered.
        command: u8,
        /// Bytes the reply has.
        expected: usize,
        /// Bytes received.
        got: usize,
    },
    /// The CRC does not match the address, command and data.
    #[error("reply to command {command} has CRC {got:#06x}, expected {expected:#06x}")]
    Crc {
        /// The command answered.
        command: u8,
        /// CRC computed over what was sent and received.
        expected: u16,
        /// CRC received.
        got: u16,
    },
    /// A write was answered with something else than the acknowledgement.
    #[error("write command {command} answered {got:#04x}, not the acknowledgement 0xff")]
    NotAcknowledged {
        /// The command.
        command: u8,
        /// The byte received.
        got: u8,
    },
}

/// Checks the answer to a write (`command`): the single acknowledgement byte.
pub fn check_ack(command: u8, reply: &[u8]) -> Result<(), ReplyError> {
    match reply.first() {
        Some(&ACK) => Ok(()),
        Some(&got) => Err(ReplyError::NotAcknowledged { command, got }),
        None => Err(ReplyError::Short {
            command,
            expected: 1,
            got: 0,
        }),
    }
}

/// The data of the reply to read `command` sent to `address`: `N` data bytes then the CRC,
/// checked over `[address, command, data]`.
pub fn read_reply<const N: usize>(
    address: u8,
    command: u8,
    reply: &[u8],
) -> Result<[u8; N], ReplyError> {
    if reply.len() < N + 2 {
        return Err(ReplyError::Short {
            command,
            expected: N + 2,
            got: reply.len(),
        });
    }
    let expected = crc16_update(crc16(&[address, command]), &reply[..N]);
    let got = u16::from_be_bytes([reply[N], reply[N + 1]]);
    if expected != got {
        return Err(ReplyError::Crc {
            command,
            expected,
            got,
        });
    }
    let mut data = [0; N];
    data.copy_from_slice(&reply[..N]);
    Ok(data)
}

/// Bytes of a reply to read `command` (data and CRC), for the reader's deadline and the bus
/// time; `None` for a command this crate does not read.
pub const fn reply_len(command: u8) -> Option<usize> {
    match command {
        command::READ_ENCODER_M1
        | command::READ_ENCODER_M2
        | command::READ_SPEED_M1
        | command::READ_SPEED_M2 => Some(5 + 2),
        command::READ_MAIN_BATTERY => Some(2 + 2),
        command::READ_SERIAL_TIMEOUT => Some(1 + 2),
        command::DRIVE_DUTY_M1_M2 | command::SET_SERIAL_TIMEOUT => Some(1),
        _ => None,
    }
}

/// An encoder reading (commands 16, 17): the 32-bit count register and its status byte (bit 0
/// underflow, bit 1 backwards, bit 2 overflow).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncoderReading {
    /// The count register (wraps at 32 bits).
    pub count: u32,
    /// The status byte.
    pub status: u8,
}

/// Decodes the reply to command 16 or 17.
pub fn encoder(address: u8, command: u8, reply: &[u8]) -> Result<EncoderReading, ReplyError> {
    let [a, b, c, d, status] = read_reply::<5>(address, command, reply)?;
    Ok(EncoderReading {
        count: u32::from_be_bytes([a, b, c, d]),
        status,
    })
}

/// Decodes the reply to command 18 or 19: the encoder's speed, counts per second. The four bytes
/// are a signed 32-bit value (as Basicmicro's own libraries read them); the status byte's
/// direction bit agrees with the sign.
pub fn encoder_speed(address: u8, command: u8, reply: &[u8]) -> Result<i32, ReplyError> {
    let [a, b, c, d, _status] = read_reply::<5>(address, command, reply)?;
    Ok(i32::from_be_bytes([a, b, c, d]))
}

/// Decodes the reply to command 24: the main battery, V.
pub fn main_battery_v(address: u8, reply: &[u8]) -> Result<f64, ReplyError> {
    let data = read_reply::<2>(address, command::READ_MAIN_BATTERY, reply)?;
    Ok(f64::from(u16::from_be_bytes(data)) / 10.0)
}

/// The signed duty (command 34) that applies `voltage_v` from a supply of `supply_v`: the ratio
/// times 32767, clamped to +-32767 (the manual's +-100 %); 0 for a supply that is not positive or
/// a voltage that is not finite.
pub fn duty_for(voltage_v: f64, supply_v: f64) -> i16 {
    if supply_v.is_nan() || supply_v <= 0.0 || !voltage_v.is_finite() {
        return 0;
    }
    (voltage_v / supply_v * 32767.0)
        .round()
        .clamp(-32767.0, 32767.0) as i16
}

#[cfg(test)]
mod tests {
    use super::status;

    #[test]
    fn the_status_words_error_bits_are_the_manuals_warnings_left_out() {
        // 32-bit table: M1 over-current warning (0x10000) and a temperature error (0x02).
        assert_eq!(status::errors(32, 0x0001_0002), 0x0002);
        assert_eq!(status::reason(32, 0x0002), "Temperature Error");
        // 16-bit table: M1 over-current warning (0x0001) only: no error; M1 driver fault.
        assert_eq!(status::errors(16, 0x0001), 0);
        assert_eq!(status::errors(16, 0x0101), 0x0100);
        assert_eq!(status::reason(16, 0x0100), "M1 Driver Fault");
        // The same bit means different things in the two tables.
        assert_eq!(status::reason(16, 0x0004), "E-Stop");
        assert_eq!(status::reason(32, 0x0004), "Temperature 2 Error");
    }

    use super::*;

    /// The catalogue's check value of CRC-16/XMODEM, the manual's routine.
    #[test]
    fn the_crc_is_the_manuals_routine() {
        assert_eq!(crc16(b"123456789"), 0x31C3);
        assert_eq!(crc16(&[]), 0);
        // Continuing a CRC equals computing it at once.
        assert_eq!(crc16_update(crc16(b"1234"), b"56789"), 0x31C3);
    }

    #[test]
    fn a_duty_request_is_address_command_big_endian_duties_and_crc() {
        let request = Request::drive_duty(0x80, [1000, -1000]);
        let bytes = request.as_bytes();
        assert_eq!(&bytes[..6], &[0x80, 34, 0x03, 0xE8, 0xFC, 0x18]);
        assert_eq!(bytes.len(), 8);
        let crc = crc16(&bytes[..6]);
        assert_eq!(&bytes[6..], &crc.to_be_bytes());
        let timeout = Request::set_serial_timeout(0x81, 2);
        assert_eq!(timeout.as_bytes().len(), 5);
        assert_eq!(&timeout.as_bytes()[..3], &[0x81, 14, 2]);
        assert_eq!(Request::read(0x80, 16).as_bytes(), &[0x80, 16]);
    }

    /// A reply as a device builds it: data, then the CRC over address, command and data.
    fn reply(address: u8, command: u8, data: &[u8]) -> Vec<u8> {
        let crc = crc16_update(crc16(&[address, command]), data);
        let mut bytes = data.to_vec();
        bytes.extend_from_slice(&crc.to_be_bytes());
        bytes
    }

    #[test]
    fn replies_are_taken_only_whole_and_with_their_crc() {
        let good = reply(0x80, 16, &[0xFF, 0xFF, 0xFF, 0xFE, 0x02]);
        let reading = encoder(0x80, 16, &good).unwrap();
        assert_eq!(reading.count, u32::MAX - 1);
        assert_eq!(reading.status, 2);
        // One bit flipped anywhere, a reply cut short, another address's reply: refused.
        let mut bad = good.clone();
        bad[2] ^= 0x10;
        assert!(matches!(
            encoder(0x80, 16, &bad),
            Err(ReplyError::Crc { command: 16, .. })
        ));
        assert_eq!(
            encoder(0x80, 16, &good[..4]),
            Err(ReplyError::Short {
                command: 16,
                expected: 7,
                got: 4
            })
        );
        assert!(
            encoder(0x81, 16, &good).is_err(),
            "the CRC covers the address"
        );
        let battery = reply(0x80, 24, &[0x00, 0xF0]);
        assert_eq!(main_battery_v(0x80, &battery).unwrap(), 24.0);
        assert_eq!(reply_len(16), Some(good.len()));
        let backwards = reply(
            0x80,
            19,
            &(-1234i32)
                .to_be_bytes()
                .into_iter()
                .chain([1])
                .collect::<Vec<_>>(),
        );
        assert_eq!(encoder_speed(0x80, 19, &backwards).unwrap(), -1234);
        assert!(
            encoder_speed(0x80, 18, &backwards).is_err(),
            "the CRC covers the command"
        );
        assert_eq!(reply_len(24), Some(battery.len()));
    }

    #[test]
    fn a_write_is_taken_only_with_its_acknowledgement() {
        assert_eq!(check_ack(34, &[0xFF]), Ok(()));
        assert_eq!(
            check_ack(34, &[0x00]),
            Err(ReplyError::NotAcknowledged {
                command: 34,
                got: 0
            })
        );
        assert!(matches!(check_ack(34, &[]), Err(ReplyError::Short { .. })));
    }

    #[test]
    fn duty_is_the_voltage_over_the_supply_clamped() {
        assert_eq!(duty_for(12.0, 24.0), 16384);
        assert_eq!(duty_for(-24.0, 24.0), -32767);
        assert_eq!(duty_for(100.0, 24.0), 32767);
        assert_eq!(duty_for(f64::NAN, 24.0), 0);
        assert_eq!(duty_for(5.0, 0.0), 0);
        assert_eq!(duty_for(5.0, f64::NAN), 0);
    }
}
