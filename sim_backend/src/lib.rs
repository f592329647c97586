//! kprl simulator backend.
