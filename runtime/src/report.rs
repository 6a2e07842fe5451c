//! An error and its causes as one line a user reads: what the command line tools print.
//!
//! Our error types name their cause in their own message (so `to_string` alone says everything,
//! for callers that keep only the text) and also expose it as `source` (for callers that walk
//! the chain). Printing both repeats each cause; this walk prints a cause only when the text
//! before it does not already contain it.
//!
//! What it must never do: drop a cause whose text appears nowhere before it.

use std::error::Error;

/// `e`, then each cause the text so far does not already contain, joined by `": "`.
pub fn error_chain(e: &(dyn Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut next = e.source();
    while let Some(cause) = next {
        let text = cause.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        next = cause.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    enum Inner {
        #[error("disk.bin: cannot read: {0}")]
        Io(#[source] std::io::Error),
    }

    #[derive(Debug, thiserror::Error)]
    enum Outer {
        #[error("loading: {0}")]
        Embeds(#[source] Inner),
        #[error("loading the artifact")]
        Wraps(#[source] Inner),
    }

    #[test]
    fn each_cause_is_printed_once() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let embedded = Outer::Embeds(Inner::Io(io()));
        assert_eq!(error_chain(&embedded), "loading: disk.bin: cannot read: no such file");
        // A message that does not name its cause gets it appended.
        let wrapped = Outer::Wraps(Inner::Io(io()));
        assert_eq!(error_chain(&wrapped), "loading the artifact: disk.bin: cannot read: no such file");
    }
}
