//! The operator's terminal for `flowactor enable`: raw mode while the switch is held, and the first
//! key (or the terminal's loss) as an event.
//!
//! What it is for: a dead-man switch that lets go on any key, Ctrl-C included (raw mode turns it
//! into a byte, not a signal), and when the terminal goes away (a closed window or SSH session
//! hangs the terminal up: `poll` says so, `read` returns nothing). [`RawMode`] restores the
//! terminal's settings when dropped, whatever ended the run.
//!
//! What it must never do: leave the terminal in raw mode, or block the caller: the key is waited
//! for on its own thread, in slices of [`POLL`] so that thread ends when asked.

use std::io::IsTerminal;
use std::os::fd::{AsRawFd, RawFd};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Result, bail};

/// How long one wait for a key lasts before the thread looks at its stop flag.
const POLL: Duration = Duration::from_millis(50);

/// Refuses when standard input or output is not a terminal (a pipe, a file, no terminal at all).
pub fn require_terminal() -> Result<()> {
    if !std::io::stdin().is_terminal() || !std::io::stdout().is_terminal() {
        bail!(
            "needs a terminal: it holds the dead-man switch while you watch the bridge and lets go on any key \
             (standard input and output must be a terminal, not a pipe or a file)"
        );
    }
    Ok(())
}

/// Standard input in raw mode (no line buffering, no echo, no signals from keys; output
/// unchanged), restored on drop.
pub struct RawMode {
    fd: RawFd,
    original: libc::termios,
}

impl std::fmt::Debug for RawMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawMode").field("fd", &self.fd).finish()
    }
}

impl RawMode {
    /// Puts standard input in raw mode; refuses when standard input or output is not a terminal.
    pub fn enter() -> Result<Self> {
        require_terminal()?;
        let fd = std::io::stdin().as_raw_fd();
        // SAFETY: an all-zero termios is a valid value of this plain C struct; tcgetattr fills it.
        let mut original: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: `fd` is standard input, open for the process's life; `original` is a valid,
        // writable termios.
        if unsafe { libc::tcgetattr(fd, &mut original) } != 0 {
            bail!("cannot read the terminal's settings: {}", std::io::Error::last_os_error());
        }
        let mut raw = original;
        raw.c_lflag &= !(libc::ICANON | libc::ECHO | libc::ISIG | libc::IEXTEN);
        raw.c_iflag &= !(libc::IXON | libc::ICRNL);
        raw.c_cc[libc::VMIN] = 1;
        raw.c_cc[libc::VTIME] = 0;
        // SAFETY: as above; `raw` is a valid termios derived from the terminal's own.
        if unsafe { libc::tcsetattr(fd, libc::TCSANOW, &raw) } != 0 {
            bail!("cannot put the terminal in raw mode: {}", std::io::Error::last_os_error());
        }
        Ok(Self { fd, original })
    }
}

impl Drop for RawMode {
    fn drop(&mut self) {
        // SAFETY: `fd` is standard input and `original` the settings tcgetattr returned for it.
        unsafe { libc::tcsetattr(self.fd, libc::TCSANOW, &self.original) };
    }
}

/// What ended the wait for a key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KeyEvent {
    /// A key: its first byte (3 is Ctrl-C).
    Key(u8),
    /// The terminal hung up or failed (the reason).
    Lost(String),
    /// The waiting thread was asked to stop.
    Stopped,
}

/// Waits on a thread for the first key on standard input, then calls `on_event` once with what
/// ended the wait. Setting the returned flag ends the thread within [`POLL`].
pub fn on_first_key(on_event: impl FnOnce(KeyEvent) + Send + 'static) -> Result<Arc<AtomicBool>> {
    let done = Arc::new(AtomicBool::new(false));
    let d = done.clone();
    let fd = std::io::stdin().as_raw_fd();
    std::thread::Builder::new().name("flowactor-enable-key".into()).spawn(move || on_event(wait_key(fd, &d)))?;
    Ok(done)
}

fn wait_key(fd: RawFd, done: &AtomicBool) -> KeyEvent {
    let timeout = i32::try_from(POLL.as_millis()).unwrap_or(50);
    while !done.load(Ordering::Acquire) {
        let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
        // SAFETY: `p` is one valid pollfd, and the count says one.
        let n = unsafe { libc::poll(&mut p, 1, timeout) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return KeyEvent::Lost(format!("waiting for a key: {e}"));
        }
        if n == 0 {
            continue;
        }
        if p.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0 && p.revents & libc::POLLIN == 0 {
            return KeyEvent::Lost("the terminal hung up".into());
        }
        let mut b = [0u8; 1];
        // SAFETY: `b` is a writable buffer of the one byte asked for.
        let r = unsafe { libc::read(fd, b.as_mut_ptr().cast(), 1) };
        return match r {
            1 => KeyEvent::Key(b[0]),
            0 => KeyEvent::Lost("the terminal closed (end of input)".into()),
            _ => KeyEvent::Lost(format!("reading a key: {}", std::io::Error::last_os_error())),
        };
    }
    KeyEvent::Stopped
}
