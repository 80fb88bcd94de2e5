//! # pdt-model
//!
//! The masked-causal Decision Transformer of the paper, on burn (issue 3): token order
//! `(s_t, R_t, a_t)`, the pre-training RTG-key mask, the action head at `R_t` and the RTG head
//! at `s_t` (SPEC.md §1). Empty until that issue lands; nothing here is used yet.
