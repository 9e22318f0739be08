//! The WIM estimator of paper section 4: the basis bank of elementary functions
//! ([`basis`]); the least-squares assembly and solvers follow.

pub mod basis;
