//! The CLI contract other checks rely on: JSON keys, exit codes, messages naming bad inputs.

use crate::common;

use std::path::Path;
use std::process::Command;

use common::{geogs_cmd, run_json};

fn geogs(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_geogs"))
        .args(args)
        .output()
        .unwrap()
}

/// Runs a CPU-only command that must succeed and print JSON.
fn json(args: &[&str]) -> serde_json::Value {
    run_json(geogs_cmd(args)).expect("needs no GPU")
}

fn fixture(rel: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/icl_mini")
        .join(rel)
        .to_str()
        .unwrap()
        .to_owned()
}

#[test]
fn eval_ate_json_has_the_contract_keys() {
    let v = json(&[
        "eval",
        "ate",
        "--ref",
        &fixture("gt_trajectory.log"),
        "--est",
        &fixture("open3d_estimated_trajectory.log"),
        "--format",
        "log",
        "--align",
        "se3",
        "--json",
    ]);
    for key in ["rmse", "mean", "median", "max", "matched", "scale"] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["matched"], 5);
    assert_eq!(v["scale"], 1.0);
    // Open3D's estimate of these frames is within a few millimetres of the reference.
    let rmse = v["rmse"].as_f64().unwrap();
    assert!(rmse > 0.0 && rmse < 0.01, "{rmse}");
}

#[test]
fn dataset_info_and_eval_images() {
    let v = json(&["dataset", "info", &fixture(""), "--json"]);
    assert_eq!(v["kind"], "icl");
    assert_eq!(v["frames"], 5);
    assert_eq!(v["has_depth"], true);
    assert_eq!(v["has_poses"], true);
    assert_eq!(v["resolution"]["width"], 160);

    let v = json(&[
        "eval",
        "images",
        "--ref",
        &fixture("image"),
        "--est",
        &fixture("image"),
        "--json",
    ]);
    assert_eq!(v["count"], 5);
    assert_eq!(v["mean_ssim"], 1.0);
    assert!(
        v["images"][0]["psnr"].is_null(),
        "identical images have infinite PSNR → null"
    );
}

#[test]
fn bad_inputs_exit_2_and_name_the_file() {
    let out = geogs(&["dataset", "info", "/definitely/not/here"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/definitely/not/here"));

    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.txt");
    std::fs::write(&bad, "1.0 0 0 0 0 0 0 1\nnot a pose line at all\n").unwrap();
    let good = fixture("gt_trajectory.log");
    let out = geogs(&[
        "eval",
        "ate",
        "--ref",
        &good,
        "--est",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.txt:2"), "{err}");

    // Evaluation flags are checked before any work starts.
    let out = geogs(&["run", "--inject-drift=-0.1", "--out", "/nonexistent/x"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--inject-drift must be a non-negative rate"),
        "{err}"
    );
    // A pipeline configuration is checked when it is read: the message names the file and
    // where in it the wrong value is.
    let cfg = dir.path().join("pipeline.json");
    let run_with_config = |text: &str| {
        std::fs::write(&cfg, text).unwrap();
        let out = geogs(&[
            "run",
            "--pipeline-config",
            cfg.to_str().unwrap(),
            "--out",
            "/nonexistent/x",
        ]);
        assert_eq!(out.status.code(), Some(2));
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = run_with_config("{\n  \"optim\": {\"pose_lr\": \"fast\"}\n}\n");
    assert!(
        err.contains("pipeline.json") && err.contains("expected f64 at line 2"),
        "{err}"
    );
    // A typo is an error that names the file, the key, its line and the key meant.
    let err = run_with_config("{\n  \"windw\": 5\n}\n");
    assert!(
        err.contains("pipeline.json")
            && err.contains("unknown key `windw` at line 2")
            && err.contains("did you mean `window`"),
        "{err}"
    );
    let out = geogs(&["run", "--seed", "3"]);
    assert_eq!(out.status.code(), Some(2), "--seed without --inject-drift");
    // A --reference trajectory is paired with the frames before any work starts: one that
    // matches no frame, or is missing, is an error that names it.
    let late = dir.path().join("late.tum");
    std::fs::write(&late, "1000 0 0 0 0 0 0 1\n").unwrap();
    for (file, says) in [
        (late.to_str().unwrap(), "no pose in"),
        ("/nonexistent/ref.tum", "/nonexistent/ref.tum"),
    ] {
        let out = geogs(&["run", "--reference", file, "--out", "/nonexistent/x"]);
        assert_eq!(out.status.code(), Some(2), "--reference {file}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(file) && err.contains(says), "{err}");
        // Each cause once (the I/O error is in the trajectory error's message and its source).
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(lines.len(), 1, "{err}");
        assert!(lines[0].matches("os error").count() <= 1, "{err}");
    }
    // Server durations are checked by the parser: `inf` used to panic at start (exit 101) and
    // `nan` to behave as 0 (issue 36).
    for (flag, value) in [
        ("--drain-timeout-s", "inf"),
        ("--drain-timeout-s", "nan"),
        ("--drain-timeout-s", "1e30"),
        ("--drain-timeout-s", "-1"),
        ("--header-timeout-s", "0"),
        ("--idle-connection-timeout-s", "inf"),
        ("--open-timeout-s", "nan"),
        ("--create-rate", "inf"),
    ] {
        let out = geogs(&["serve", &format!("{flag}={value}")]);
        assert_eq!(out.status.code(), Some(2), "{flag} {value}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(flag) && !err.contains("panicked"), "{err}");
    }
    // Models: only megaloc= on `run` (VGGT is a prior), and a missing file says so.
    for (model, says) in [
        ("vggt=m.onnx", "--prior vggt:"),
        ("netvlad=m.onnx", "megaloc=PATH.onnx"),
        ("megaloc=/nonexistent/megaloc.onnx", "does not exist"),
    ] {
        let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_mini");
        let out = geogs(&[
            "run",
            sample.to_str().unwrap(),
            "--model",
            model,
            "--out",
            "/nonexistent/x",
        ]);
        assert_ne!(out.status.code(), Some(0), "--model {model}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "--model {model}: {err}");
    }
}

#[test]
fn embedded_pipeline_sample_is_a_complete_rgbd_sequence() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let v = json(&["dataset", "info", dir.to_str().unwrap(), "--json"]);
    assert_eq!(v["frames"], 60);
    assert_eq!(v["frames_with_pose"], 60);
    assert_eq!(v["has_depth"], true);
    assert_eq!(v["resolution"]["width"], 320);
    // Its TUM copy of the reference trajectory is the same trajectory as the .log.
    let tum = dir.join("open3d_trajectory.tum");
    let log = dir.join("open3d_trajectory.log");
    let v = json(&[
        "eval",
        "ate",
        "--ref",
        log.to_str().unwrap(),
        "--est",
        tum.to_str().unwrap(),
        "--align",
        "none",
        "--json",
    ]);
    assert!(v["max"].as_f64().unwrap() < 1e-6, "{v}");
}

/// `geogs demo` (the README's main job) end to end on the embedded sample's first frames,
/// with a short pipeline: the summary it prints is the one it wrote, and every file it names
/// is there and is what it claims (TUM trajectory of every frame, a PLY with the reported
/// Gaussians, an MCAP log, a novel view whose PSNR the test recomputes).
#[test]
fn demo_streams_the_sample_and_fetches_everything_over_rest() {
    const FRAMES: usize = 10;
    let dir = tempfile::tempdir().unwrap();
    let mut pipeline = geogs::slam::pipeline::PipelineConfig::default();
    pipeline.optim.iterations_per_keyframe = 20;
    pipeline.final_iterations = 10;
    pipeline.keyframe_threshold_px = 20.0;
    // A quarter of the primitives: the demo's outputs are under test, lavapipe pays per primitive.
    pipeline.expand.dog.gain = 2.0;
    let cfg = dir.path().join("pipeline.json");
    std::fs::write(&cfg, serde_json::to_string(&pipeline).unwrap()).unwrap();
    let out = dir.path().join("geogs-out");
    let Some(v) = run_json(geogs_cmd(&[
        "demo",
        "--limit",
        &FRAMES.to_string(),
        "--pipeline-config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ])) else {
        return;
    };
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(v, written);
    assert_eq!(v["frames"], FRAMES);
    let keyframes = v["keyframes"].as_array().unwrap();
    assert!(!keyframes.is_empty() && keyframes[0] == 0, "{v}");
    let ate = v["ate_rmse_m"].as_f64().unwrap();
    assert!(ate < 0.02, "ATE {ate} m over {FRAMES} RGB-D frames");

    let tum = std::fs::read_to_string(out.join("trajectory.txt")).unwrap();
    let traj = geogs::trajectory::Trajectory::parse(&tum, geogs::trajectory::TrajectoryFormat::Tum)
        .unwrap();
    assert_eq!(traj.len(), FRAMES);
    let kf = std::fs::read_to_string(out.join("keyframes.txt")).unwrap();
    assert_eq!(
        kf.lines().filter(|l| !l.starts_with('#')).count(),
        keyframes.len()
    );

    let ply = std::fs::read(out.join("map.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..ply.len().min(2048)]);
    let gaussians = v["gaussians"].as_u64().unwrap();
    assert!(gaussians > 0);
    assert!(
        header.contains(&format!("element vertex {gaussians}\n")),
        "{header}"
    );
    let log = std::fs::read(out.join("log.mcap")).unwrap();
    assert_eq!(&log[..8], b"\x89MCAP0\r\n");

    // The novel view is a frame no keyframe is: held out.
    let nv = &v["novel_view"];
    let frame = nv["frame"].as_u64().unwrap() as usize;
    assert!(!keyframes.contains(&serde_json::json!(frame)), "{v}");
    let render = ::image::open(out.join("novel_view.png")).unwrap().to_rgb8();
    assert_eq!(render.dimensions(), (320, 240));
    let image = ::image::open(Path::new(env!("CARGO_MANIFEST_DIR")).join(format!(
        "tests/fixtures/icl_livingroom1_60/image/{frame:05}.jpg"
    )))
    .unwrap()
    .to_rgb8();
    use geogs::eval::image_metrics::{psnr, ImageF64};
    let p = psnr(&ImageF64::from_rgb8(&image), &ImageF64::from_rgb8(&render));
    assert!(
        (p - nv["psnr_db"].as_f64().unwrap()).abs() < 1e-6,
        "{p} vs {nv}"
    );
    // A view of the room, not a blank or a misplaced map: the image's own mean colour
    // everywhere scores 14.0 dB against frame 3 (the one this run picks), black 2.1 dB; the
    // render gives ~27.6 dB.
    assert!(p > 20.0, "novel view PSNR {p} dB");
    for k in keyframes {
        let k = k.as_u64().unwrap();
        assert!(out.join(format!("keyframes/{k:05}.png")).is_file());
    }
}

/// `geogs demo --serve`: after the demo the server stays up, the printed viewer address
/// serves the page and the session, and SIGTERM ends it with exit 0.
#[test]
fn demo_serve_keeps_the_viewer_up_until_sigterm() {
    use std::io::{BufRead, BufReader, Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let mut pipeline = common::test_pipeline();
    pipeline.optim.iterations_per_keyframe = 2;
    pipeline.final_iterations = 1;
    let cfg = dir.path().join("pipeline.json");
    std::fs::write(&cfg, serde_json::to_string(&pipeline).unwrap()).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_geogs"))
        .args([
            "demo",
            "--limit",
            "3",
            "--serve",
            "--json",
            "--pipeline-config",
        ])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("out"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // A failing assertion below must not leave the server serving.
    struct KillOnDrop(std::process::Child);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let stdout = child.stdout.take().unwrap();
    let mut child = KillOnDrop(child);
    let mut log = String::new();
    let url = loop {
        let mut line = String::new();
        if stderr.read_line(&mut line).unwrap() == 0 {
            let _ = child.0.wait();
            if log.contains("no GPU adapter") && std::env::var("GEOGS_REQUIRE_GPU").is_err() {
                geogs::skips::skipped(&log);
                return;
            }
            panic!("geogs demo --serve ended without a viewer line:\n{log}");
        }
        log.push_str(&line);
        if let Some(rest) = line.trim().strip_prefix("geogs demo: the viewer is at ") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    let mut line = String::new();
    stderr.read_line(&mut line).unwrap();
    let token = line
        .trim()
        .rsplit_once("keep it out of URLs): ")
        .map(|(_, t)| t.to_string())
        .unwrap_or_else(|| panic!("no token line: {line}"));
    assert!(!url.contains(&token));
    // The summary is on stdout as one JSON object, before serving.
    let mut summary = String::new();
    BufReader::new(stdout).read_line(&mut summary).unwrap();
    let v: serde_json::Value = serde_json::from_str(&summary).unwrap();
    let id = v["session_id"].as_str().unwrap();
    assert!(url.ends_with(&format!("/viewer/#session={id}")), "{url}");
    let addr = url
        .strip_prefix("http://")
        .and_then(|u| u.split('/').next())
        .unwrap();
    let get = |path: &str| {
        let mut c = std::net::TcpStream::connect(addr).unwrap();
        write!(
            c,
            "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {token}\r\n\
             Connection: close\r\n\r\n"
        )
        .unwrap();
        let mut text = String::new();
        c.read_to_string(&mut text).unwrap();
        text
    };
    let page = get("/viewer/");
    assert!(page.starts_with("HTTP/1.1 200"), "{page}");
    assert!(page.contains("GeoGS viewer"), "{page}");
    let session = get(&format!("/v1/sessions/{id}"));
    assert!(session.starts_with("HTTP/1.1 200"), "{session}");
    assert!(session.contains("\"state\":\"closed\""), "{session}");
    let term = Command::new("kill")
        .args(["-TERM", &child.0.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    assert!(child.0.wait().unwrap().success(), "exit 0 after SIGTERM");
}

/// The server's arguments in `file`: the JSON array of strings after `prefix` (CMD, command:,
/// args:) that starts with "serve", e.g. `CMD ["serve", "--grpc", …]`.
fn args_line(file: &str, text: &str, prefix: &str) -> Vec<String> {
    text.lines()
        .map(str::trim)
        .filter_map(|l| l.strip_prefix(prefix))
        .filter_map(|rest| serde_json::from_str::<Vec<String>>(rest.trim()).ok())
        .find(|a| a.first().is_some_and(|c| c == "serve"))
        .unwrap_or_else(|| panic!("{file}: no {prefix} [\"serve\", …] line"))
}

/// The value after `flag` in `args`.
fn flag<'a>(args: &'a [String], flag: &str) -> &'a str {
    let i = args
        .iter()
        .position(|a| a == flag)
        .unwrap_or_else(|| panic!("no {flag} in {args:?}"));
    &args[i + 1]
}

fn port_of(addr: &str) -> u16 {
    addr.rsplit(':').next().unwrap().parse().unwrap()
}

/// Docker cannot run here, so docker/ is kept right by its invariants: every server flag the
/// Dockerfile, compose file and Kubernetes manifest pass exists; ports, probes and the health
/// check name the ports the server listens on; the env variables are the ones the server and
/// `ort` read; the data dir is on the volume; the grace period covers the drain; Envoy routes on
/// the header the server sets; what the Dockerfile copies exists.
#[test]
fn docker_files_agree_with_the_server() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let read = |rel: &str| std::fs::read_to_string(root.join(rel)).unwrap();
    let (dockerfile, compose, k8s, envoy) = (
        read("docker/Dockerfile"),
        read("docker/compose.yaml"),
        read("docker/k8s/geogs.yaml"),
        read("docker/k8s/envoy.yaml"),
    );
    let help = String::from_utf8(geogs(&["serve", "--help"]).stdout).unwrap();
    let runs = [
        (
            "docker/Dockerfile",
            args_line("Dockerfile", &dockerfile, "CMD"),
        ),
        (
            "docker/compose.yaml",
            args_line("compose", &compose, "command:"),
        ),
        ("docker/k8s/geogs.yaml", args_line("k8s", &k8s, "args:")),
    ];
    for (file, args) in &runs {
        assert_eq!(args[0], "serve", "{file}");
        for a in args.iter().filter(|a| a.starts_with("--")) {
            assert!(
                help.contains(&format!("{a} ")),
                "{file}: geogs serve has no {a}"
            );
        }
        assert!(
            flag(args, "--data-dir").starts_with("/data/"),
            "{file}: data off the volume"
        );
    }
    // The server reads the key from this variable; ort the library path from that one.
    assert!(help.contains("[env: GEOGS_API_KEY]"));
    assert!(compose.contains("GEOGS_API_KEY:") && k8s.contains("name: GEOGS_API_KEY"));
    assert!(dockerfile.contains(&format!(
        "ENV {}=/usr/local/lib/libonnxruntime.so",
        geogs::prior::runtime::DYLIB_ENV
    )));
    assert!(
        dockerfile.contains("ln -s") && dockerfile.contains("/usr/local/lib/libonnxruntime.so\n")
    );
    let ort_pin = read("requirements-dev.txt")
        .lines()
        .find(|l| l.starts_with("onnxruntime=="))
        .unwrap()
        .to_string();
    assert!(
        dockerfile.contains(&ort_pin),
        "the image's ONNX Runtime is not {ort_pin}"
    );
    // graphics: the NVIDIA Container Toolkit mounts the Vulkan ICD only with it.
    assert!(dockerfile.contains("NVIDIA_DRIVER_CAPABILITIES=graphics,compute,utility"));

    // Dockerfile: the ports it exposes are the ones it serves on; the health check hits REST.
    let docker = &runs[0].1;
    let (grpc, http) = (
        port_of(flag(docker, "--grpc")),
        port_of(flag(docker, "--http")),
    );
    let expose = dockerfile
        .lines()
        .find(|l| l.starts_with("EXPOSE"))
        .unwrap();
    assert_eq!(expose, format!("EXPOSE {grpc} {http}"));
    assert!(dockerfile.contains(&format!("http://127.0.0.1:{http}/healthz")));
    assert!(dockerfile.contains("VOLUME /data") && dockerfile.contains("STOPSIGNAL SIGTERM"));
    let user = dockerfile.lines().find(|l| l.starts_with("USER ")).unwrap();
    let uid: u32 = user[5..].trim().parse().expect("USER as a numeric uid");
    assert_ne!(uid, 0, "the image runs as root");
    for line in dockerfile
        .lines()
        .filter(|l| l.starts_with("COPY ") && !l.contains("--from"))
    {
        let parts: Vec<_> = line.split_whitespace().collect();
        for src in &parts[1..parts.len() - 1] {
            assert!(
                root.join(src).exists(),
                "Dockerfile copies {src}, which is missing"
            );
        }
    }

    // compose: publishes the Dockerfile's ports; the grace period covers the drain.
    let c = &runs[1].1;
    assert_eq!(port_of(flag(c, "--grpc")), grpc);
    assert_eq!(port_of(flag(c, "--http")), http);
    for p in [grpc, http] {
        assert!(
            compose.contains(&format!(":{p}:{p}\"")),
            "compose does not publish {p}"
        );
    }
    let drain: f64 = flag(c, "--drain-timeout-s").parse().unwrap();
    let grace: f64 = compose
        .lines()
        .find_map(|l| l.trim().strip_prefix("stop_grace_period: "))
        .unwrap()
        .trim_end_matches('s')
        .parse()
        .unwrap();
    assert!(
        grace >= drain + 60.0,
        "stop_grace_period {grace} s vs drain {drain} s"
    );
    assert!(compose.contains("geogs-data:/data"));

    // Kubernetes: one port for gRPC and REST, probes on it, GPU, grace, user, volume.
    let k = &runs[2].1;
    assert_eq!(flag(k, "--http"), "same");
    let kport = port_of(flag(k, "--grpc"));
    assert!(k8s.contains(&format!("containerPort: {kport}}}")));
    assert!(k8s.contains(&format!("httpGet: {{path: /readyz, port: {kport}}}")));
    assert!(k8s.contains(&format!("httpGet: {{path: /healthz, port: {kport}}}")));
    assert!(k8s.contains("nvidia.com/gpu: 1"));
    assert!(k8s.contains(&format!("runAsUser: {uid}")));
    assert!(k8s.contains("mountPath: /data"));
    let kdrain: f64 = flag(k, "--drain-timeout-s").parse().unwrap();
    let kgrace: f64 = k8s
        .lines()
        .find_map(|l| l.trim().strip_prefix("terminationGracePeriodSeconds: "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(
        kgrace >= kdrain + 60.0,
        "grace {kgrace} s vs drain {kdrain} s"
    );

    // Envoy: hashes on the header the server sets, to the pods' port, health from /readyz.
    assert!(envoy.contains(&format!(
        "header: {{header_name: {}}}",
        geogs::service::grpc::SESSION_HEADER
    )));
    assert!(envoy.contains("lb_policy: RING_HASH"));
    assert!(envoy.contains(&format!("address: geogs-pods, port_value: {kport}}}")));
    // Envoy's health is liveness: a full or draining pod keeps serving the sessions it holds.
    assert!(envoy.contains("path: /healthz") && !envoy.contains("/readyz\n"));
    assert!(k8s.contains("publishNotReadyAddresses: true"));
}

/// `geogs bench place --model megaloc=…` measures a MegaLoc model through the same benchmark
/// (here the test-built model of its contract on the embedded sample), and a wrong `--model`
/// is refused.
#[test]
fn bench_place_measures_a_megaloc_model() {
    let dir = tempfile::tempdir().unwrap();
    let Some(model) = common::tiny_megaloc(dir.path(), "megaloc.onnx", &[]) else {
        return;
    };
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let data = data.to_str().unwrap();
    let flag = format!("megaloc={}", model.display());
    let args = [
        "bench",
        "place",
        "--data",
        data,
        "--stride",
        "5",
        "--min-gap",
        "10",
        "--model",
        &flag,
        "--json",
    ];
    let v = json(&args);
    assert_eq!(v["descriptor"], "megaloc", "{v}");
    assert_eq!(v["frames"], 12, "{v}");
    let out = geogs(&[
        "bench",
        "place",
        "--data",
        data,
        "--model",
        "netvlad=x.onnx",
    ]);
    assert_ne!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stderr).contains("megaloc=PATH.onnx"));
}

/// `geogs prior check` on exports with the real models' contracts (fixed size, metadata,
/// external data: the test-built models): it prints what the pipeline gets, dumps the tensors
/// with their shapes, checks a MegaLoc export too, and refuses frames of another aspect with
/// the message that names the export size.
#[test]
fn prior_check_reports_what_an_export_gives() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["--rank", "4", "--static", "392", "518", "--external"];
    let Some(vggt) = common::tiny_vggt(dir.path(), "vggt.onnx", &args) else {
        return;
    };
    let frames: Vec<String> = [0, 10, 20]
        .iter()
        .map(|i| {
            let f = format!("tests/fixtures/icl_livingroom1_60/image/{i:05}.jpg");
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join(f)
                .display()
                .to_string()
        })
        .collect();
    let dump = dir.path().join("dump");
    let mut cmd = vec!["prior", "check", vggt.to_str().unwrap(), "--images"];
    cmd.extend(frames.iter().map(String::as_str));
    cmd.extend(["--dump", dump.to_str().unwrap()]);
    let out = geogs(&cmd);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("geogs_input_size = 518x392"), "{text}");
    assert!(
        text.contains("3 frames of 320x240 fed as 518x392"),
        "{text}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dump.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["kind"], "vggt");
    assert_eq!(report["frames"].as_array().unwrap().len(), 3);
    let k = &report["frames"][1]["intrinsics_frame"];
    assert_eq!(
        (k["width"].as_u64(), k["height"].as_u64()),
        (Some(320), Some(240))
    );
    for (name, shape) in [
        ("input", vec![3, 3, 392, 518]),
        ("depth", vec![1, 3, 392, 518, 1]),
        ("depth_frame", vec![3, 240, 320]),
    ] {
        let t = &report["tensors"][name];
        let want: Vec<serde_json::Value> = shape.iter().map(|&n| n.into()).collect();
        assert_eq!(t["shape"], serde_json::Value::from(want.clone()), "{name}");
        let bytes = std::fs::metadata(dump.join(t["file"].as_str().unwrap()))
            .unwrap()
            .len();
        assert_eq!(bytes, 4 * shape.iter().product::<u64>(), "{name}");
    }

    // 16:9 frames become 518x294 in VGGT's preprocessing: refused, naming both sizes.
    let wide = dir.path().join("wide.png");
    image::RgbImage::from_pixel(64, 36, image::Rgb([1, 2, 3]))
        .save(&wide)
        .unwrap();
    let out = geogs(&[
        "prior",
        "check",
        vggt.to_str().unwrap(),
        "--images",
        wide.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("exported for 518x392 input") && err.contains("--height 294"),
        "{err}"
    );

    let megaloc =
        common::tiny_megaloc(dir.path(), "megaloc.onnx", &["--fixed", "336", "448"]).unwrap();
    let mut cmd = vec!["prior", "check", megaloc.to_str().unwrap(), "--images"];
    cmd.extend(frames.iter().map(String::as_str));
    let out = geogs(&cmd);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("MegaLoc, exported for 448x336: 3 frames of 320x240 fed as 448x336"),
        "{text}"
    );
    assert!(text.contains(" 1.000"), "{text}");
}

/// `geogs config show` prints what a run would get: the preset's values at the frames' size,
/// a `--pipeline-config` file laid over them, and an unknown key as an error naming it and
/// the nearest valid one.
#[test]
fn config_show_prints_the_effective_configuration() {
    let fast = json(&["config", "show", "--preset", "fast", "--size", "640x480"]);
    assert_eq!(fast["working_size"], serde_json::json!([160, 120]));
    assert_eq!(fast["pipeline"]["optim"]["iterations_per_keyframe"], 50);
    assert_eq!(fast["pipeline"]["final_iterations"], 500);
    let paper = json(&["config", "show", "--preset", "paper", "--size", "640x480"]);
    assert_eq!(paper["working_size"], serde_json::json!([640, 480]));
    let mono = json(&["config", "show", "--monocular"]);
    assert_eq!(mono["pipeline"]["final_pose_refinement"], true);

    let dir = std::env::temp_dir().join(format!("geogs-config-show-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let patch = dir.join("patch.json");
    std::fs::write(
        &patch,
        r#"{"final_iterations": 7, "optim": {"pose_lr": 0.5}}"#,
    )
    .unwrap();
    let patched = json(&[
        "config",
        "show",
        "--pipeline-config",
        patch.to_str().unwrap(),
    ]);
    assert_eq!(patched["pipeline"]["final_iterations"], 7);
    assert_eq!(patched["pipeline"]["optim"]["pose_lr"], 0.5);
    assert_eq!(patched["pipeline"]["optim"]["iterations_per_keyframe"], 50);

    let typo = dir.join("typo.json");
    std::fs::write(&typo, r#"{"windw": 5}"#).unwrap();
    let out = geogs(&[
        "config",
        "show",
        "--pipeline-config",
        typo.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("windw") && err.contains("`window`") && err.contains("typo.json"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
