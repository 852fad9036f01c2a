//! Writes `blobs/dqn-reactive-v1.bin`, the DQN blob the firmware ships until a
//! trained network replaces it: a 9 → 8 → 4 MLP whose weights are set by hand,
//! not learned. Each hidden unit is one readable feature (x0..x2 = normalised
//! front/left/right distance, x3/x4 = sin/cos of the goal bearing):
//!
//! | unit | value | meaning |
//! |---|---|---|
//! | h0 | relu(10·x0 − 1.5) | front open beyond 0.3 m |
//! | h1 | relu(10·x0 − 3.5) | saturates h0 beyond 0.7 m (h0 − h1 ≤ 2) |
//! | h2 | relu(10·x1 − 10·x2) | more room on the left |
//! | h3 | relu(10·x2 − 10·x1) | more room on the right |
//! | h4 | relu(x3) | goal to the left |
//! | h5 | relu(−x3) | goal to the right |
//! | h6 | relu(x4) | goal in the front half |
//! | h7 | relu(1.5 − 10·x0) | front blocked (closer than 0.3 m) |
//!
//! Outputs: forward = h0 − h1 + 0.5·h6 − h7; left = 0.2 + 0.3·h2 + 2.5·h4 + 0.5·h7;
//! right = 0.2 + 0.3·h3 + 2.5·h5 + 0.5·h7; stop = −1.
//!
//! Run: `cargo run -p hybridnav-firmware --example write_reactive_blob`
use hybridnav_firmware::dqn::write_blob;

fn main() -> std::io::Result<()> {
    let mut w1 = [[0f32; 9]; 8];
    let mut b1 = [0f32; 8];
    (w1[0][0], b1[0]) = (10.0, -1.5);
    (w1[1][0], b1[1]) = (10.0, -3.5);
    (w1[2][1], w1[2][2]) = (10.0, -10.0);
    (w1[3][2], w1[3][1]) = (10.0, -10.0);
    w1[4][3] = 1.0;
    w1[5][3] = -1.0;
    w1[6][4] = 1.0;
    (w1[7][0], b1[7]) = (-10.0, 1.5);
    let w2: [[f32; 8]; 4] = [
        [1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.5, -1.0],
        [0.0, 0.0, 0.3, 0.0, 2.5, 0.0, 0.0, 0.5],
        [0.0, 0.0, 0.0, 0.3, 0.0, 2.5, 0.0, 0.5],
        [0.0; 8],
    ];
    let b2 = [0.0, 0.2, 0.2, -1.0];
    let params: Vec<f32> = w1.iter().flatten().chain(&b1).chain(w2.iter().flatten()).chain(&b2).copied().collect();
    let mut buf = [0u8; 1024];
    let n = write_blob("reactive-v1", &[9, 8, 4], &params, 0, &mut buf).expect("valid shape");
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/blobs/dqn-reactive-v1.bin");
    std::fs::write(path, &buf[..n])?;
    println!("wrote {path} ({n} bytes)");
    Ok(())
}
