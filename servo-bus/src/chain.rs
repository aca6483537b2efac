//! One serial port and the servos chained on it: transactions with timeouts and retries, and
//! the errors that name the servo and what it said.

use crate::protocol::{CodecError, Decoder, ErrorBits, Packet, instruction, wire_us};
use serialport::{ClearBuffer, SerialPort};
use std::time::{Duration, Instant};

/// Why the servo bus cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum ChainError {
    #[error(
        "cannot open the serial port {port}: {cause} (is the adapter plugged in, and may you \
         use it? see docs/hardware.md)"
    )]
    Open {
        port: String,
        cause: serialport::Error,
    },
    #[error("serial port {port}: {cause}")]
    Io { port: String, cause: std::io::Error },
    #[error(
        "{servo} gave no answer to {instruction} within {waited_ms:.1} ms ({tries} tries): \
         check its cable, id and baud rate; if the port itself is slow (a USB adapter's \
         latency timer at its 16 ms default: the udev rule in docs/hardware.md), raise \
         hardware.reply_timeout_ms"
    )]
    NoReply {
        servo: String,
        instruction: &'static str,
        waited_ms: f64,
        tries: u32,
    },
    #[error("{servo} answered {instruction} with a corrupt packet ({tries} tries): {detail}")]
    Corrupt {
        servo: String,
        instruction: &'static str,
        detail: CodecError,
        tries: u32,
    },
    #[error("{servo} said {error} to {instruction}")]
    Servo {
        servo: String,
        instruction: &'static str,
        error: ErrorBits,
    },
    #[error("{servo} answered {instruction} with {got} bytes, {expected} expected")]
    Short {
        servo: String,
        instruction: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{servo} is model {model}, not an AX-12A (12)")]
    Model { servo: String, model: u16 },
    #[error(
        "id {id} (hardware.imu_id) is model {model}, not the IMU this bus reads ({}: \
         docs/hardware.md, An IMU)",
        crate::imu::MODEL
    )]
    ImuModel { id: u8, model: u16 },
    #[error("{0}")]
    Other(String),
}

/// A status packet's error bits and parameters.
#[derive(Clone, Copy, Debug)]
pub struct Reply {
    pub error: ErrorBits,
    params: [u8; 16],
    len: usize,
}

impl Reply {
    pub fn params(&self) -> &[u8] {
        &self.params[..self.len]
    }
}

/// What a chain counts.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct ChainStats {
    pub transactions: u64,
    /// Tries after a missing or corrupt reply.
    pub retries: u64,
    /// Packets of another servo, or late, that were skipped.
    pub strays: u64,
    pub corrupt: u64,
    pub timeouts: u64,
    /// State reads of a step that got no usable reply in every try: the servo's last reading
    /// stood in (`hardware.missed_reads` in a row of one servo stop the run).
    pub missed_reads: u64,
    /// Bytes written to the port (every instruction packet, retries included).
    pub bytes_sent: u64,
    /// Bytes read from the port (status packets, and whatever else came).
    pub bytes_received: u64,
}

/// A serial port with its servos.
pub struct Chain {
    name: String,
    port: Box<dyn SerialPort>,
    baud: u32,
    return_delay: Duration,
    timeout: Duration,
    tries: u32,
    decoder: Decoder,
    pub stats: ChainStats,
}

/// A servo as errors name it: its id and joint.
pub type Who = (u8, usize);

fn name(who: Who) -> String {
    if who.1 == crate::imu::WHO {
        return format!("the IMU (id {})", who.0);
    }
    shared::hardware::servo_name(who.0, who.1)
}

impl Chain {
    /// Opens `port` at `baud` (raw, 8N1, no flow control).
    pub fn open(
        port: &str,
        baud: u32,
        return_delay_us: u32,
        reply_timeout_ms: f32,
        tries: u32,
    ) -> Result<Chain, ChainError> {
        let opened = serialport::new(port, baud)
            .timeout(Duration::from_millis(10))
            .open()
            .map_err(|cause| ChainError::Open {
                port: port.to_string(),
                cause,
            })?;
        Ok(Chain {
            name: port.to_string(),
            port: opened,
            baud,
            return_delay: Duration::from_micros(u64::from(return_delay_us)),
            timeout: Duration::from_secs_f32(reply_timeout_ms / 1000.0),
            tries,
            decoder: Decoder::default(),
            stats: ChainStats::default(),
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// How long a reply may be late beyond its wire time and return delay.
    pub fn set_reply_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// The servos' return delay this chain waits for (from the config, or 500 µs until set).
    pub fn set_return_delay(&mut self, us: u32) {
        self.return_delay = Duration::from_micros(u64::from(us));
    }

    fn io(&self, cause: std::io::Error) -> ChainError {
        ChainError::Io {
            port: self.name.clone(),
            cause,
        }
    }

    /// Sends a packet no servo answers (a broadcast, a SYNC_WRITE).
    pub fn send(&mut self, packet: &Packet) -> Result<(), ChainError> {
        self.stats.transactions += 1;
        self.stats.bytes_sent += packet.bytes().len() as u64;
        self.port
            .write_all(packet.bytes())
            .map_err(|e| self.io(e))?;
        // The next instruction may follow at once: the adapter queues it behind this one.
        Ok(())
    }

    /// Sends `packet` to `who` and returns its status packet (with `reply_len` parameters),
    /// trying again on a missing or corrupt reply. A servo's error bits are an error.
    pub fn request(
        &mut self,
        packet: &Packet,
        who: Who,
        reply_len: usize,
    ) -> Result<Reply, ChainError> {
        let what = instruction::name(packet.code());
        let wire = wire_us(packet.bytes().len() + 6 + reply_len, self.baud);
        let patience = Duration::from_secs_f64(wire * 1e-6) + self.return_delay + self.timeout;
        let mut last = None;
        for attempt in 0..self.tries {
            if attempt > 0 {
                self.stats.retries += 1;
            }
            self.stats.transactions += 1;
            self.decoder.clear();
            self.port
                .clear(ClearBuffer::Input)
                .map_err(|e| self.io(e.into()))?;
            self.stats.bytes_sent += packet.bytes().len() as u64;
            self.port
                .write_all(packet.bytes())
                .map_err(|e| self.io(e))?;
            match self.await_reply(who.0, reply_len, Instant::now() + patience)? {
                Ok(reply) => return check(reply, who, what, reply_len),
                Err(e) => last = Some(e),
            }
        }
        Err(match last {
            Some(Some(detail)) => ChainError::Corrupt {
                servo: name(who),
                instruction: what,
                detail,
                tries: self.tries,
            },
            _ => ChainError::NoReply {
                servo: name(who),
                instruction: what,
                waited_ms: patience.as_secs_f64() * 1e3,
                tries: self.tries,
            },
        })
    }

    /// The status packet of `id` with `len` parameters (or an error) arriving before
    /// `deadline`; `Err(None)` when none came in time, `Err(Some(e))` when a corrupt one did.
    /// A status of another servo, or of `id` with another length (the late answer to an
    /// earlier instruction), is skipped.
    #[allow(clippy::type_complexity)]
    fn await_reply(
        &mut self,
        id: u8,
        len: usize,
        deadline: Instant,
    ) -> Result<Result<Reply, Option<CodecError>>, ChainError> {
        let mut buf = [0u8; 64];
        let mut late = false;
        loop {
            while let Some(p) = self.decoder.packet() {
                match p {
                    Ok(p)
                        if p.id() == id
                            && (p.params().len() == len
                                || (p.code() != 0 && p.params().is_empty())) =>
                    {
                        let mut reply = Reply {
                            error: ErrorBits(p.code()),
                            params: [0; 16],
                            len: p.params().len(),
                        };
                        reply.params[..reply.len].copy_from_slice(p.params());
                        return Ok(Ok(reply));
                    }
                    Ok(_) => self.stats.strays += 1,
                    Err(e) => {
                        self.stats.corrupt += 1;
                        return Ok(Err(Some(e)));
                    }
                }
            }
            let now = Instant::now();
            if now >= deadline {
                // This process may have woken after its deadline with the status already in
                // the port's buffer (a busy machine): what came in time is not a timeout.
                if !late && self.read_now(&mut buf)? {
                    late = true;
                    continue;
                }
                self.stats.timeouts += 1;
                return Ok(Err(None));
            }
            self.port
                .set_timeout(deadline - now)
                .map_err(|e| self.io(e.into()))?;
            match self.port.read(&mut buf[..self.decoder.room().min(64)]) {
                Ok(n) => {
                    self.stats.bytes_received += n as u64;
                    self.decoder.push(&buf[..n]);
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io(e)),
            }
        }
    }
}

impl ChainError {
    /// A missing or corrupt reply: what a noisy or busy bus does now and then, unlike a
    /// servo's own error bits or a port that is gone.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            ChainError::NoReply { .. } | ChainError::Corrupt { .. }
        )
    }
}

impl Chain {
    /// Whatever bytes the port holds now, without waiting; whether there were any.
    fn read_now(&mut self, buf: &mut [u8; 64]) -> Result<bool, ChainError> {
        self.port
            .set_timeout(Duration::ZERO)
            .map_err(|e| self.io(e.into()))?;
        let room = self.decoder.room().min(buf.len());
        match self.port.read(&mut buf[..room]) {
            Ok(n) if n > 0 => {
                self.stats.bytes_received += n as u64;
                self.decoder.push(&buf[..n]);
                Ok(true)
            }
            Ok(_) => Ok(false),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                ) =>
            {
                Ok(false)
            }
            Err(e) => Err(self.io(e)),
        }
    }
}

fn check(reply: Reply, who: Who, what: &'static str, len: usize) -> Result<Reply, ChainError> {
    if !reply.error.is_empty() {
        return Err(ChainError::Servo {
            servo: name(who),
            instruction: what,
            error: reply.error,
        });
    }
    if reply.len != len {
        return Err(ChainError::Short {
            servo: name(who),
            instruction: what,
            got: reply.len,
            expected: len,
        });
    }
    Ok(reply)
}
