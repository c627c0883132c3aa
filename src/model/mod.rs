//! The learning core shared by `train` and `evaluate`: the hourglass push network with its
//! target encodings, the network inputs, the paper's losses including the Gaussian kernel loss,
//! the training data, and a trained model as saved on disk.

pub mod averaging;
pub mod data;
pub mod device;
pub mod fast;
pub mod free_space;
pub mod input;
pub mod loss;
pub mod network;
pub mod policy;
pub mod saved;
pub mod symmetry;
