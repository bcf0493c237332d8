//! Label Studio's ML backend protocol, as Curio speaks it: the project's labeling config
//! ([`Interface`]: a `Choices` over an `Image`), the tasks and webhook events Label Studio
//! sends ([`Task`], [`Event`]), the predictions it is sent back ([`prediction`]), a task's
//! images as bytes ([`ImageStore`]), and the [`Ledger`] of which annotation taught what, kept in
//! the learner's state so that each annotation is learned once. No learner here: the
//! `curio label-studio` command joins this to one.
#![deny(missing_docs)]

pub mod images;
pub mod labeling;
pub mod ledger;
pub mod messages;

pub use images::ImageStore;
pub use labeling::{ImageField, Interface};
pub use ledger::{Decision, Entry, Ledger};
pub use messages::{prediction, Annotation, Answer, Event, Task};

/// What Label Studio (or whoever calls the backend) sent that Curio cannot use.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    /// The project's labeling config.
    #[error("labeling config: {0}")]
    LabelingConfig(String),
    /// A request body.
    #[error("{0}")]
    Body(String),
    /// An image could not be read.
    #[error("image `{image}`: {message}")]
    Image {
        /// The image as the task names it.
        image: String,
        /// What went wrong.
        message: String,
    },
}
