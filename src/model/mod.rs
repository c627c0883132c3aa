//! The learning core shared by `train` and `evaluate`: the hourglass push network with its
//! target encodings, and the paper's losses including the Gaussian kernel loss.
//!
//! Status: the network and the losses are built and tested; the training loop and the `train`
//! subcommand are not written yet (see the `train` issue).

pub mod data;
pub mod loss;
pub mod network;
