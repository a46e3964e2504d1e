//! The sparsedeform viewer as a library: the binary `sparsedeform-viewer` is [`cli::main`];
//! the tests drive [`app::ViewerApp`] headless.

pub mod app;
pub mod camera;
pub mod cli;
pub mod document;
pub mod fixture;
pub mod gpu_deform;
pub mod headless;
pub mod ik_mode;
pub mod render;
pub mod skeleton_file;
pub mod track;
