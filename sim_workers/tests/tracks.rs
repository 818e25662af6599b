//! Point tracks: exact tracks from the simulator, and the Lucas-Kanade tracker measured
//! against them.

mod common;

use mujoco_rs::prelude::*;
use sim_workers::human::prompt_for;
use sim_workers::rng::SimRng;
use sim_workers::tracks::SimTruth;
use sim_workers::tracks::{Query, exact_tracks, sample_queries, sample_queries_over_time, track_error};
use sim_workers::{
    Frame, GeneratedVideo, GenerationRequest, Level, LucasKanade, SceneSpec, SimHumanConfig, SimHumanGenerator, Split,
    TrackError, Tracker,
};

const SIZE: u32 = 128;

fn video(task: &str, split: Split, seed: u64) -> (SceneSpec, GeneratedVideo, SimTruth) {
    let suite = common::suite();
    let spec = SceneSpec::sample(&suite, task, split, seed).expect("scene");
    let mut g = SimHumanGenerator::new(suite, SimHumanConfig { width: SIZE, height: SIZE, ..Default::default() });
    let req = GenerationRequest {
        first_frame: g.first_frame(&spec).expect("frame"),
        prompt: prompt_for(&spec.instruction),
        seed,
        frames: 24,
        fps: 8.0,
        scene: Some(spec.clone()),
    };
    let (v, t) = g.generate_with_truth(&req, true).expect("video");
    (spec, v, t.expect("truth"))
}

fn geoms_of(truth: &SimTruth, body: usize) -> Vec<usize> {
    (0..truth.geom_body.len()).filter(|&g| truth.geom_body[g] == body).collect()
}

fn body_id(spec: &SceneSpec, name: &str) -> usize {
    let env = sim_workers::Env::new(&common::suite(), spec.clone()).expect("env");
    env.model().name_to_id(MjtObjBase::mjOBJ_BODY, name).expect("body")
}

#[test]
fn exact_tracks_of_static_points_stay_put() {
    let (spec, _, truth) = video("push_block", Split::Train, 1);
    let table = body_id(&spec, "world");
    let mut rng = SimRng::new(1, "q");
    let q = sample_queries(&truth.depth_seg[0], SIZE, SIZE, &geoms_of(&truth, table), 1.0, 40, &mut rng);
    let tr = exact_tracks(&truth, &q).expect("tracks");
    for t in 0..tr.frames {
        for (n, start) in q.iter().enumerate() {
            let (xy, _) = tr.at(t, n).expect("point");
            assert!(
                (xy[0] - start.xy[0]).abs() < 0.01 && (xy[1] - start.xy[1]).abs() < 0.01,
                "static point {n} moved to {xy:?} at frame {t}"
            );
        }
    }
    let hidden = (0..tr.frames * tr.points).filter(|&i| !tr.visible[i]).count();
    assert!(hidden < tr.frames * tr.points / 4, "{hidden} of {} static samples hidden", tr.frames * tr.points);
}

#[test]
fn exact_tracks_of_the_moved_object_follow_it() {
    let (spec, _, truth) = video("pick_block", Split::Train, 2);
    let block = body_id(&spec, &spec.target_object().expect("block").body_name());
    let mut rng = SimRng::new(2, "q");
    let q = sample_queries(&truth.depth_seg[0], SIZE, SIZE, &geoms_of(&truth, block), 1.0, 20, &mut rng);
    let tr = exact_tracks(&truth, &q).expect("tracks");
    let last = tr.frames - 1;
    let moved = (0..tr.points).map(|n| {
        let (a, _) = tr.at(0, n).expect("p");
        let (b, _) = tr.at(last, n).expect("p");
        f64::from(a[0] - b[0]).hypot(f64::from(a[1] - b[1]))
    });
    assert!(moved.fold(0.0, f64::max) > 5.0, "the lifted block's points did not move in the image");
    // Wherever a tracked point is visible, the segmentation there shows the block.
    let mut checked = 0;
    for t in 0..tr.frames {
        for n in 0..tr.points {
            let (xy, vis) = tr.at(t, n).expect("p");
            if !vis {
                continue;
            }
            let (u, v) = (xy[0].round() as u32, xy[1].round() as u32);
            let g = truth.depth_seg[t].geom[(v * SIZE + u) as usize];
            let on_block = usize::try_from(g).is_ok_and(|g| truth.geom_body[g] == block);
            // Points on the block's silhouette may round onto a neighbour pixel.
            let near = (-1i32..=1).any(|dv| {
                (-1i32..=1).any(|du| {
                    let (uu, vv) = (u as i32 + du, v as i32 + dv);
                    uu >= 0
                        && vv >= 0
                        && (uu as u32) < SIZE
                        && (vv as u32) < SIZE
                        && usize::try_from(truth.depth_seg[t].geom[(vv as u32 * SIZE + uu as u32) as usize])
                            .is_ok_and(|g| truth.geom_body[g] == block)
                })
            });
            assert!(on_block || near, "visible point {n} at frame {t} is not on the block");
            checked += 1;
        }
    }
    assert!(checked > tr.points * tr.frames / 2, "only {checked} visible samples");
}

#[test]
fn lucas_kanade_error_against_exact_tracks_is_bounded() {
    // (median, p90, kept) for uniform query points and for points on the moved object.
    let (mut uniform, mut object, mut moving) = (Vec::new(), Vec::new(), Vec::new());
    for (task, split, seed) in
        [("push_block", Split::Train, 3), ("pick_mug", Split::Eval(Level::OTG), 4), ("open_drawer", Split::Train, 5)]
    {
        let (spec, v, truth) = video(task, split, seed);
        let on: Vec<usize> = spec
            .target_object()
            .map(|o| geoms_of(&truth, body_id(&spec, &o.body_name())))
            .unwrap_or_else(|| geoms_of(&truth, body_id(&spec, "drawer")));
        for (share, out) in [(0.0, &mut uniform), (1.0, &mut object)] {
            let mut rng = SimRng::new(seed, "q");
            let q = sample_queries(&truth.depth_seg[0], SIZE, SIZE, &on, share, 64, &mut rng);
            let exact = exact_tracks(&truth, &q).expect("exact");
            let lk = LucasKanade::default().track(&v.frames, &q).expect("lk");
            let (median, p90, kept) = track_error(&lk, &exact, 0.0).expect("overlap");
            let what = if share > 0.0 { "object" } else { "uniform" };
            eprintln!(
                "{task} ({what}): LK median {median:.2} px, p90 {p90:.2} px, kept {:.0}% of visible samples",
                kept * 100.0
            );
            out.push((median, p90, kept));
            if let Some((m, p, k)) = track_error(&lk, &exact, 2.0) {
                eprintln!("{task} ({what}, moved >= 2 px): LK median {m:.2} px, p90 {p:.2} px, kept {:.0}%", k * 100.0);
                moving.push((m, p, k));
            }
        }
    }
    let worst = |v: &[(f64, f64, f64)], k: usize| v.iter().map(|a| [a.0, a.1, a.2][k]).fold(0.0, f64::max);
    let least_kept = |v: &[(f64, f64, f64)]| v.iter().map(|a| a.2).fold(1.0, f64::min);
    assert!(worst(&uniform, 0) < 1.0 && worst(&uniform, 1) < 2.0, "uniform points: {uniform:?}");
    assert!(worst(&object, 0) < 2.0 && worst(&object, 1) < 6.0, "object points: {object:?}");
    // Flat, untextured table and walls are where LK rightly gives up.
    assert!(least_kept(&uniform) > 0.15 && least_kept(&object) > 0.3, "kept too few: {uniform:?} {object:?}");
    // Moving object points are mostly occluded by the hand that moves them; where LK keeps
    // one, it is within a few pixels (medians 5.2 px for the lifted mug on the unseen
    // scenes' checkered table, 4.1 px for the drawer; 3 px bounded both on the plain tables of
    // the generator's version 1).
    assert!(!moving.is_empty() && worst(&moving, 0) < 6.0, "moving samples: {moving:?}");
}

#[test]
fn bad_tracker_input_is_named() {
    let lk = LucasKanade::default();
    let q = |x: f32, y: f32| Query::first([x, y]);
    assert_eq!(lk.track(&[], &[q(1.0, 1.0)]), Err(TrackError::NoFrames));
    let a = Frame { width: 16, height: 16, rgb: vec![0; 16 * 16 * 3] };
    let b = Frame { width: 8, height: 16, rgb: vec![0; 8 * 16 * 3] };
    let e = lk.track(&[a.clone(), b], &[q(1.0, 1.0)]).expect_err("sizes").to_string();
    assert!(e.contains("frame 1") && e.contains("8x16"), "{e}");
    let e = lk.track(&[a.clone(), a.clone()], &[q(3.0, 40.0)]).expect_err("outside").to_string();
    assert!(e.contains("query point 0") && e.contains("outside"), "{e}");
    let late = [q(1.0, 1.0), Query { t: 2, xy: [1.0, 1.0] }];
    let e = lk.track(&[a.clone(), a], &late).expect_err("frame").to_string();
    assert!(e.contains("query point 1 is in frame 2") && e.contains("2 frames"), "{e}");
}

#[test]
fn a_stored_query_without_a_frame_is_a_first_frame_query() {
    // Pairs of format 1 store `[x, y]`; format 2 `{t, xy}`.
    let old: Vec<Query> = serde_json::from_str("[[3.0, 4.5]]").expect("format 1");
    assert_eq!(old, vec![Query::first([3.0, 4.5])]);
    let new = Query { t: 7, xy: [1.0, 2.0] };
    let text = serde_json::to_string(&new).expect("json");
    assert_eq!(serde_json::from_str::<Query>(&text).expect("format 2"), new);
}

#[test]
fn queries_on_the_hand_follow_it_before_and_after_their_frame() {
    // The generated video's first frame has no hand (it enters from out of view), so the
    // paper's first-frame queries never land on it; these are drawn where it is shown.
    let (spec, _, truth) = video("trace_flat", Split::Eval(Level::MG), 3);
    let hand = body_id(&spec, "human_hand");
    assert_eq!(truth.hand_geoms(), geoms_of(&truth, hand));
    let shown = |t: usize| {
        truth.depth_seg[t]
            .geom
            .iter()
            .filter(|&&g| usize::try_from(g).is_ok_and(|g| truth.geom_body[g] == hand))
            .count()
    };
    assert_eq!(shown(0), 0, "the first generated frame shows the hand");
    let mut rng = SimRng::new(3, "q");
    let q = sample_queries_over_time(&truth, &truth.hand_geoms(), 24, &mut rng);
    assert_eq!(q.len(), 24);
    let tr = exact_tracks(&truth, &q).expect("tracks");
    let mut travel = 0.0f64;
    for (n, query) in q.iter().enumerate() {
        let s = query.t as usize;
        assert!(s > 0 && shown(s) >= sim_workers::tracks::MIN_QUERY_PIXELS, "query {n} in frame {s}");
        let px = (query.xy[1] as u32 * SIZE + query.xy[0] as u32) as usize;
        let g = usize::try_from(truth.depth_seg[s].geom[px]).expect("a geom");
        assert_eq!(truth.geom_body[g], hand, "query {n} is not on the hand");
        let (at, vis) = tr.at(s, n).expect("point");
        assert!(vis && (at[0] - query.xy[0]).abs() < 0.01 && (at[1] - query.xy[1]).abs() < 0.01, "query {n}: {at:?}");
        assert!(!tr.at(0, n).expect("point").1, "query {n} visible in the first frame, where no hand is");
        let seen: Vec<[f32; 2]> = (0..tr.frames).filter_map(|t| tr.at(t, n).filter(|p| p.1).map(|p| p.0)).collect();
        let far = seen.iter().map(|p| f64::from(p[0] - at[0]).hypot(f64::from(p[1] - at[1]))).fold(0.0, f64::max);
        travel = travel.max(far);
    }
    assert!(travel > 10.0, "the hand's points moved at most {travel:.1} px over the video");
}

#[test]
fn lucas_kanade_recovers_a_known_motion() {
    // A rendered, textured first frame shifted by known sub-pixel amounts (bilinear warp).
    let (_, v, _) = video("pick_mug", Split::Eval(Level::OTG), 1);
    let f0 = &v.frames[0];
    let shift = |dx: f32, dy: f32| {
        let mut rgb = vec![0u8; f0.rgb.len()];
        for y in 0..SIZE {
            for x in 0..SIZE {
                let (sx, sy) = (x as f32 - dx, y as f32 - dy);
                let (x0, y0) =
                    (sx.floor().clamp(0.0, (SIZE - 2) as f32) as u32, sy.floor().clamp(0.0, (SIZE - 2) as f32) as u32);
                let (fx, fy) = ((sx - x0 as f32).clamp(0.0, 1.0), (sy - y0 as f32).clamp(0.0, 1.0));
                for c in 0..3 {
                    let p = |xx: u32, yy: u32| f32::from(f0.rgb[((yy * SIZE + xx) * 3 + c) as usize]);
                    let val = p(x0, y0) * (1.0 - fx) * (1.0 - fy)
                        + p(x0 + 1, y0) * fx * (1.0 - fy)
                        + p(x0, y0 + 1) * (1.0 - fx) * fy
                        + p(x0 + 1, y0 + 1) * fx * fy;
                    rgb[((y * SIZE + x) * 3 + c) as usize] = val.round() as u8;
                }
            }
        }
        Frame { width: SIZE, height: SIZE, rgb }
    };
    let motion = [(0.0, 0.0), (1.3, -0.6), (3.1, -1.4), (5.6, -2.2)];
    let frames: Vec<Frame> = motion.iter().map(|&(dx, dy)| shift(dx, dy)).collect();
    // Queries on textured pixels away from the border: the strongest gradients.
    let gray = |x: u32, y: u32| {
        let i = ((y * SIZE + x) * 3) as usize;
        f32::from(f0.rgb[i]) + f32::from(f0.rgb[i + 1]) + f32::from(f0.rgb[i + 2])
    };
    let mut cands: Vec<(f32, [f32; 2])> = (12..SIZE - 12)
        .flat_map(|y| (12..SIZE - 12).map(move |x| (x, y)))
        .map(|(x, y)| {
            (((gray(x + 1, y) - gray(x - 1, y)).abs() + (gray(x, y + 1) - gray(x, y - 1)).abs()), [x as f32, y as f32])
        })
        .collect();
    cands.sort_by(|a, b| b.0.total_cmp(&a.0));
    let points: Vec<[f32; 2]> = cands.iter().step_by(7).take(40).map(|c| c.1).collect();
    // The same points queried in the first frame (tracked forwards) and where the last frame
    // shows them (tracked backwards).
    for s in [0, motion.len() - 1] {
        let (sx, sy) = motion[s];
        let queries: Vec<Query> = points.iter().map(|p| Query { t: s as u32, xy: [p[0] + sx, p[1] + sy] }).collect();
        let tracks = LucasKanade::default().track(&frames, &queries).expect("lk");
        let mut errs = Vec::new();
        for (t, &(dx, dy)) in motion.iter().enumerate() {
            for (n, p) in points.iter().enumerate() {
                let (xy, vis) = tracks.at(t, n).expect("point");
                if vis {
                    errs.push(f64::from(xy[0] - p[0] - dx).hypot(f64::from(xy[1] - p[1] - dy)));
                }
            }
        }
        errs.sort_by(f64::total_cmp);
        let median = errs[errs.len() / 2];
        assert!(
            errs.len() > points.len() * motion.len() / 2,
            "LK lost most points of a plain shift (queries in frame {s})"
        );
        assert!(median < 0.25, "median error {median:.3} px on a known shift (queries in frame {s})");
    }
}
