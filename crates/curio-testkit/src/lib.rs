//! Curio's test helpers (a dev-dependency only):
//!
//! - [`mutate`]: seeded, bounded input mutation for the property tests of the file parsers.
//! - [`system`]: what the system tests need from the host: Debian packages installed when
//!   missing, daemons started on 127.0.0.1 and stopped by pid, free ports, bounded waits.
#![deny(missing_docs)]

pub mod mutate;
pub mod system;

pub use mutate::{never_panics, Mutator};
