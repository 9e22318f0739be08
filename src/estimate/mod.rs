//! The WIM estimator of paper section 4: the basis bank of elementary functions
//! ([`basis`]) and the paper's least-squares method ([`paper`]); the station's default
//! method (filtered basis, offsets, sparse solver) follows.

pub mod basis;
pub mod paper;
