//! Prints the encoder training step's time breakdown (convert / forward / backward / Adam).
//!
//! `cargo run --release -p agent-core --example encoder_profile`
use agent_core::{encoder_train_throughput, EncoderConfig};

fn main() {
    agent_core::rng::configure_cpu_threads();
    let cfg = EncoderConfig::default();
    let t = encoder_train_throughput(&cfg, 64, 5, 30, 1).unwrap();
    println!("{t:?}");
}
