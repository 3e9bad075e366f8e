//! A CAN bus behind a small trait: classic CAN 2.0 frames with 11-bit
//! standard ids (what the PiPER speaks, 1 Mbit/s), a Linux SocketCAN
//! implementation (cargo feature `socketcan`) and an in-memory bus whose
//! other end is a [`CanDevice`] in the same process, for tests and for the
//! hardware-free `driver check`. CI cannot open a CAN socket at all (the
//! address family is not supported and there is no `vcan`), so everything
//! above this trait is tested on the in-memory bus.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

/// One classic CAN frame (standard 11-bit id, 0 to 8 data bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    /// The 11-bit identifier (0..=0x7FF).
    pub id: u16,
    /// Data length code: how many of `data` are valid (0..=8).
    pub len: u8,
    /// The data bytes; those past `len` are zero.
    pub data: [u8; 8],
}

impl CanFrame {
    /// A frame with `id` and `data` (at most 8 bytes; longer is cut to 8,
    /// an id over 11 bits is masked: the constructor for frames this crate
    /// builds itself, whose ids and lengths are constants).
    pub fn new(id: u16, data: &[u8]) -> Self {
        let len = data.len().min(8);
        let mut d = [0u8; 8];
        d[..len].copy_from_slice(&data[..len]);
        Self {
            id: id & 0x7FF,
            len: len as u8,
            data: d,
        }
    }

    /// The valid data bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }
}

/// Why a bus call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CanError {
    /// The interface could not be opened (missing, down, no permission).
    #[error("{interface}: cannot open: {why}")]
    Open {
        /// The interface (`can0`).
        interface: String,
        /// Why.
        why: String,
    },
    /// Sending or receiving failed (bus off, interface gone, buffer full).
    #[error("{interface}: {why}")]
    Io {
        /// The interface.
        interface: String,
        /// Why.
        why: String,
    },
}

/// A CAN bus the host talks on.
pub trait CanBus: Send {
    /// The interface's name (`can0`, `mem:left`).
    fn interface(&self) -> &str;
    /// Queues one frame for sending.
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError>;
    /// The next received frame if one is waiting; `None` at once otherwise.
    fn try_recv(&mut self) -> Result<Option<CanFrame>, CanError>;
}

/// The other end of an in-memory bus: a device simulated in this process.
/// Frames reach it synchronously as the host sends them, and it is asked
/// for what it sends whenever the host reads, so a test on a virtual clock
/// is deterministic.
pub trait CanDevice: Send {
    /// A frame the host sent.
    fn on_frame(&mut self, frame: &CanFrame);
    /// Appends the frames the device has sent since it was last asked.
    fn poll(&mut self, out: &mut VecDeque<CanFrame>);
}

/// A host end of an in-memory bus to `device`.
pub struct MemBus {
    interface: String,
    device: Arc<Mutex<dyn CanDevice>>,
    rx: VecDeque<CanFrame>,
    /// Whether `try_recv` has asked the device since the queue last ran dry
    /// (the device is asked once per empty queue, so a read loop ends).
    asked: bool,
}

impl MemBus {
    /// A bus named `interface` whose other end is `device`.
    pub fn new(interface: impl Into<String>, device: Arc<Mutex<dyn CanDevice>>) -> Self {
        Self {
            interface: interface.into(),
            device,
            rx: VecDeque::new(),
            asked: false,
        }
    }
}

impl CanBus for MemBus {
    fn interface(&self) -> &str {
        &self.interface
    }

    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        self.device
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .on_frame(frame);
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<CanFrame>, CanError> {
        if self.rx.is_empty() {
            if self.asked {
                // one drain per call sequence: the next read asks again
                self.asked = false;
                return Ok(None);
            }
            self.device
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .poll(&mut self.rx);
            self.asked = true;
        }
        let f = self.rx.pop_front();
        if f.is_none() {
            self.asked = false;
        }
        Ok(f)
    }
}

/// Linux SocketCAN (cargo feature `socketcan`): a raw CAN socket on an
/// interface brought up at 1 Mbit/s (`ip link set can0 up type can
/// bitrate 1000000`).
#[cfg(feature = "socketcan")]
pub struct SocketCanBus {
    interface: String,
    socket: socketcan::CanSocket,
}

#[cfg(feature = "socketcan")]
impl SocketCanBus {
    /// Opens `interface` non-blocking.
    pub fn open(interface: &str) -> Result<Self, CanError> {
        use socketcan::Socket;
        let open = |why: String| CanError::Open {
            interface: interface.into(),
            why,
        };
        let socket = socketcan::CanSocket::open(interface).map_err(|e| open(e.to_string()))?;
        socket
            .set_nonblocking(true)
            .map_err(|e| open(e.to_string()))?;
        Ok(Self {
            interface: interface.into(),
            socket,
        })
    }
}

#[cfg(feature = "socketcan")]
impl CanBus for SocketCanBus {
    fn interface(&self) -> &str {
        &self.interface
    }

    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        use socketcan::{EmbeddedFrame, Socket, StandardId};
        let io = |why: String| CanError::Io {
            interface: self.interface.clone(),
            why,
        };
        let id = StandardId::new(frame.id).ok_or_else(|| io(format!("id {:#x}", frame.id)))?;
        let f = socketcan::CanFrame::new(id, frame.bytes())
            .ok_or_else(|| io(format!("frame {:#x} of {} bytes", frame.id, frame.len)))?;
        self.socket.write_frame(&f).map_err(|e| io(e.to_string()))
    }

    fn try_recv(&mut self) -> Result<Option<CanFrame>, CanError> {
        use socketcan::{EmbeddedFrame, Frame, Socket};
        loop {
            match self.socket.read_frame() {
                Ok(f) => {
                    // extended-id, remote and error frames are not the PiPER's
                    if f.is_extended() || f.is_remote_frame() || f.is_error_frame() {
                        continue;
                    }
                    let id = match f.id() {
                        socketcan::Id::Standard(s) => s.as_raw(),
                        socketcan::Id::Extended(_) => continue,
                    };
                    return Ok(Some(CanFrame::new(id, f.data())));
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) => {
                    return Err(CanError::Io {
                        interface: self.interface.clone(),
                        why: e.to_string(),
                    });
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Echo(Vec<CanFrame>);
    impl CanDevice for Echo {
        fn on_frame(&mut self, f: &CanFrame) {
            self.0.push(*f);
        }
        fn poll(&mut self, out: &mut VecDeque<CanFrame>) {
            out.extend(self.0.drain(..));
        }
    }

    #[test]
    fn a_read_loop_on_the_memory_bus_ends_and_sees_every_frame_once() {
        let dev = Arc::new(Mutex::new(Echo(Vec::new())));
        let mut bus = MemBus::new("mem:0", dev);
        for i in 0..3u8 {
            bus.send(&CanFrame::new(0x100 + u16::from(i), &[i]))
                .unwrap();
        }
        let mut got = Vec::new();
        while let Some(f) = bus.try_recv().unwrap() {
            got.push(f);
        }
        assert_eq!(got.len(), 3);
        assert_eq!(got[2].id, 0x102);
        assert_eq!(got[2].bytes(), &[2]);
        assert_eq!(bus.try_recv().unwrap(), None);
        bus.send(&CanFrame::new(0x7FF, &[1, 2, 3, 4, 5, 6, 7, 8, 9]))
            .unwrap();
        let f = bus.try_recv().unwrap().unwrap();
        assert_eq!((f.id, f.len), (0x7FF, 8));
    }
}
