//! The command line: arguments, the headless screenshot and benchmark, and the window.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::app::{Gfx, Mode, ViewerApp};
use crate::document::Document;
use crate::{headless, ik_mode, track};


/// The one-line usage.
pub const USAGE: &str = "usage: sparsedeform-viewer MODEL [TRACK] [--ik SKELETON] [--frame N] [--details on|off] \
[--wireframe] [--bones] [--msaa 1|4] [--synthesis auto|gpu|cpu] [--move CONTROL=dx,dy,dz] [--screenshot OUT.png] [--size WxH] [--bench-frames N [--json OUT]]";

/// Parsed command line.
#[derive(Debug, Default, PartialEq)]
pub struct Args {
    pub model: PathBuf,
    pub track: Option<PathBuf>,
    pub skeleton: Option<PathBuf>,
    pub frame: usize,
    pub details: bool,
    pub screenshot: Option<PathBuf>,
    pub size: [u32; 2],
    pub bench_frames: Option<usize>,
    pub json: Option<PathBuf>,
    pub wireframe: bool,
    /// `--msaa 1|4`: MSAA samples (default: 4 on a GPU, 1 on a software rasteriser).
    pub msaa: Option<u32>,
    pub bones: bool,
    /// `--synthesis`: where the mesh is synthesised.
    pub synthesis: Synthesis,
    /// `--move C=dx,dy,dz`: drag control C by an offset before rendering (IK in IK mode).
    pub moves: Vec<(usize, [f64; 3])>,
}

/// Where the viewer synthesises the mesh (`--synthesis`).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub enum Synthesis {
    /// On the GPU where the device is a real GPU with compute shaders (`gpu_deform.rs`), else
    /// the CPU (a software rasteriser runs the core's synthesis faster than its compute shaders).
    #[default]
    Auto,
    /// On the GPU, or an error saying why not.
    Gpu,
    /// On the CPU (the core's synthesis, as `sparsedeform synth` runs it).
    Cpu,
}

pub fn parse_args(args: &[String]) -> Result<Args, String> {
    let mut out = Args { details: true, size: [960, 720], ..Default::default() };
    let mut positional = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = |name: &str| it.next().cloned().ok_or_else(|| format!("{name} needs a value"));
        match a.as_str() {
            "--ik" | "--skeleton" => out.skeleton = Some(value(a)?.into()),
            "--frame" => out.frame = value(a)?.parse().map_err(|_| "--frame needs a frame number".to_string())?,
            "--details" => {
                out.details = match value(a)?.as_str() {
                    "on" => true,
                    "off" => false,
                    v => return Err(format!("--details must be on or off, got {v:?}")),
                }
            }
            "--screenshot" => out.screenshot = Some(value(a)?.into()),
            "--size" => {
                let v = value(a)?;
                let parsed = v.split_once(['x', 'X']).and_then(|(w, h)| Some([w.parse().ok()?, h.parse().ok()?]));
                out.size = parsed.filter(|s: &[u32; 2]| (1..=8192).contains(&s[0]) && (1..=8192).contains(&s[1])).ok_or_else(|| format!("--size must be WxH in pixels (up to 8192), got {v:?}"))?;
            }
            "--bench-frames" => out.bench_frames = Some(value(a)?.parse().ok().filter(|&n| n > 0).ok_or_else(|| "--bench-frames needs a positive count".to_string())?),
            "--json" => out.json = Some(value(a)?.into()),
            "--wireframe" => out.wireframe = true,
            "--msaa" => out.msaa = Some(value(a)?.parse().ok().filter(|n| [1, 4].contains(n)).ok_or_else(|| "--msaa must be 1 or 4".to_string())?),
            "--bones" => out.bones = true,
            "--synthesis" => {
                out.synthesis = match value(a)?.as_str() {
                    "auto" => Synthesis::Auto,
                    "gpu" => Synthesis::Gpu,
                    "cpu" => Synthesis::Cpu,
                    v => return Err(format!("--synthesis must be auto, gpu or cpu, got {v:?}")),
                }
            }
            "--move" => {
                let v = value(a)?;
                let parsed = v.split_once('=').and_then(|(c, d)| {
                    let d: Vec<f64> = d.split(',').map(|x| x.trim().parse().ok()).collect::<Option<_>>()?;
                    Some((c.trim().parse().ok()?, <[f64; 3]>::try_from(d).ok()?))
                });
                out.moves.push(parsed.filter(|(_, d)| d.iter().all(|x| x.is_finite())).ok_or_else(|| format!("--move must be CONTROL=dx,dy,dz, got {v:?}"))?);
            }
            s if s.starts_with("--") => return Err(format!("unknown option {s}")),
            _ => positional.push(PathBuf::from(a)),
        }
    }
    match positional.len() {
        1 | 2 => {
            out.model = positional.remove(0);
            out.track = positional.pop();
        }
        0 => return Err("a MODEL file is needed".into()),
        _ => return Err(format!("too many arguments: {}", positional.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" "))),
    }
    Ok(out)
}

/// The app over the document, on `gfx`, at the frame, details and mode the arguments ask for.
pub fn build_app(args: &Args, doc: Document, gfx: Gfx) -> Result<ViewerApp, String> {
    if args.frame >= doc.n_frames() {
        return Err(format!("--frame {} is out of range (the track has {} frames)", args.frame, doc.n_frames()));
    }
    let ik = match &doc.skeleton {
        Some(_) => Some(ik_mode::IkRig::new(&doc)?),
        None => None,
    };
    let mut app = ViewerApp::new(doc, gfx, ik);
    match args.synthesis {
        Synthesis::Auto => {}
        Synthesis::Gpu => app.set_gpu(true).map_err(|e| format!("--synthesis gpu: {e}"))?,
        Synthesis::Cpu => app.set_gpu(false)?,
    }
    app.set_frame(args.frame);
    app.details = args.details;
    app.wireframe = args.wireframe;
    app.bone_colors = args.bones && app.doc.bone_colors.is_some();
    app.refresh_colors();
    app.mode = if app.ik.is_some() { Mode::Ik } else { Mode::Edit };
    for &(c, d) in &args.moves {
        if c >= app.pose.len() {
            return Err(format!("--move: control {c} is out of range (the model has {})", app.pose.len()));
        }
        if app.mode == Mode::Ik && !app.ik.as_ref().is_some_and(|r| r.end_effectors().contains(&c)) {
            return Err(format!("--move: control {c} is not an end effector of the skeleton (IK mode moves only those)"));
        }
        app.update_mesh();
        let p = app.pose[c];
        app.move_control(c, [p[0] + d[0], p[1] + d[1], p[2] + d[2]]);
        app.update_mesh();
    }
    if app.ik.is_none() {
        app.mode = Mode::View;
    }
    Ok(app)
}

pub fn run(args: &Args) -> Result<(), String> {
    let doc = Document::open(&args.model, args.track.as_deref(), args.skeleton.as_deref())?;
    if args.screenshot.is_some() || args.bench_frames.is_some() {
        let (mut gfx, adapter) = headless::device()?;
        gfx.samples = args.msaa.unwrap_or(gfx.samples);
        let mut app = build_app(args, doc, gfx)?;
        if let Some(path) = &args.screenshot {
            let pixels = app.snapshot(args.size)?;
            headless::write_png(path, args.size, &pixels)?;
        }
        if let Some(n) = args.bench_frames {
            let report = headless::bench(&mut app, adapter, args.size, n);
            let text = serde_json::to_string_pretty(&report).expect("the report serialises");
            match &args.json {
                Some(path) => track::atomic_write(path, text.as_bytes())?,
                None => println!("{text}"),
            }
        }
        return Ok(());
    }
    let options = eframe::NativeOptions {
        renderer: eframe::Renderer::Wgpu,
        viewport: egui::ViewportBuilder::default().with_inner_size([1280.0, 860.0]).with_title("sparsedeform viewer"),
        ..Default::default()
    };
    let title = format!("sparsedeform viewer: {}", args.model.display());
    let mut doc = Some(doc);
    eframe::run_native(
        &title,
        options,
        Box::new(|cc| {
            let rs = cc.wgpu_render_state.as_ref().ok_or("eframe started without wgpu")?;
            let doc = doc.take().expect("the app is created once");
            Ok(Box::new(build_app(args, doc, Gfx::from_render_state(rs))?))
        }),
    )
    .map_err(|e| format!("cannot open the viewer window: {e}"))
}

/// Runs the viewer on `argv` (without the program name); the process exit code.
pub fn main(argv: Vec<String>) -> ExitCode {
    if argv.iter().any(|a| a == "--version") {
        println!("sparsedeform-viewer {}", env!("CARGO_PKG_VERSION"));
        return ExitCode::SUCCESS;
    }
    if argv.iter().any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    let args = match parse_args(&argv) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("sparsedeform-viewer: {e}\n{USAGE}");
            return ExitCode::from(2);
        }
    };
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sparsedeform-viewer: error: {e}");
            ExitCode::from(1)
        }
    }
}
