//! `sparsedeform-viewer`: the standalone viewer of trained sparsedeform models.
//!
//! ```text
//! sparsedeform-viewer MODEL [TRACK] [--ik SKELETON] [--frame N] [--details on|off]
//!                     [--wireframe] [--bones] [--msaa 1|4] [--synthesis auto|gpu|cpu]
//!                     [--move CONTROL=dx,dy,dz]
//!                     [--screenshot OUT.png] [--size WxH] [--bench-frames N [--json OUT]]
//! ```
//! With `--screenshot` one frame is rendered offscreen and written as PNG; with
//! `--bench-frames` that many frames are played offscreen and their timings printed as JSON;
//! `--move` drags a control point by an offset first (through IK with a skeleton, where only
//! end effectors move); `--synthesis` picks where the mesh is synthesised (default: on a
//! real GPU's compute shaders, `gpu_deform.rs`, else the CPU); otherwise a window opens. Errors print one line and exit with code 1 (2: bad arguments).

fn main() -> std::process::ExitCode {
    sparsedeform_viewer::cli::main(std::env::args().skip(1).collect())
}

