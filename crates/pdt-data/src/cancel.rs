//! The one way to stop long work (conversion, training, evaluation, collection): a shared flag
//! the front end sets (Ctrl-C, SIGTERM) and the work checks between units. It sits in the
//! bottom crate so every crate above can take it.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A stop request, shared by clones. `Cancel::default()` is never set.
#[derive(Clone, Debug, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// Asks every holder to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// The flag itself, for a signal handler to set (the command line's SIGINT and SIGTERM).
    pub fn flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_request() {
        let a = Cancel::default();
        let b = a.clone();
        assert!(!b.is_cancelled());
        a.cancel();
        assert!(b.is_cancelled());
        assert!(!Cancel::default().is_cancelled());
    }
}
