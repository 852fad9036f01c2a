//! llm-worker's library: the llama.cpp engine ([`engine`]) and the decision
//! logic around it ([`worker`]: queueing, candidate scoring, the fallback).
//! The `llm-worker` binary serves them on the bus; `hybridnav-lora` uses the
//! engine's own rendering and tokenisation, so that the adapter it distils is
//! trained on exactly the tokens the worker evaluates.

pub mod engine;
pub mod prefix_store;
pub mod worker;
