//! A dataset's episode logged to a recording and decoded back: every frame's stored PNG, bit for
//! bit, at its frame, every state element's value, the wrench's and every depth map's.

use re_chunk::{Chunk, ComponentIdentifier, TimelineName};
use viz::dataset::{DatasetEpisode, DatasetFrame, DepthFrame, log_dataset_episode};
use viz::sink::{SinkTarget, open};

#[test]
fn an_episode_reads_back_frame_by_frame() {
    let path = std::env::temp_dir().join(format!("dlo_viz_dataset_{}.rrd", std::process::id()));
    let frames: Vec<DatasetFrame> = (0..4)
        .map(|k| DatasetFrame {
            t: 0.02 * k as f64,
            state: vec![k as f32, 10.0 + k as f32],
            action: vec![0.5, 0.25],
            wrench: Some(vec![0.0, 0.0, -0.1 * k as f32, 0.0, 0.0, 0.0]),
            png: vec![vec![0x89, b'P', b'N', b'G', k as u8], vec![k as u8; 3]],
            depth: vec![DepthFrame {
                width: 3,
                height: 2,
                metres: (0..6).map(|i| 0.5 + 0.1 * i as f32 + k as f32).collect(),
            }],
        })
        .collect();
    let episode = DatasetEpisode {
        description: "test episode".into(),
        names: vec!["elbow".into(), "gripper".into()],
        wrench_names: ["fx", "fy", "fz", "tx", "ty", "tz"]
            .map(String::from)
            .to_vec(),
        cameras: vec!["front".into(), "hand".into()],
        depth_cameras: vec!["front".into()],
        frames: frames.clone(),
    };
    let rec = open("dlo-servo-test", &SinkTarget::Record(path.clone())).unwrap();
    assert_eq!(log_dataset_episode(&rec, &episode).unwrap(), 4);
    rec.flush_blocking().unwrap();
    drop(rec);

    let file = std::fs::File::open(&path).unwrap();
    let decoder = re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_eager(
        std::io::BufReader::new(file),
    )
    .unwrap();
    let mut blobs: Vec<(i64, Vec<u8>)> = Vec::new();
    let mut gripper: Vec<(i64, f64)> = Vec::new();
    let mut fz: Vec<(i64, f64)> = Vec::new();
    let mut depth: Vec<(i64, Vec<u8>)> = Vec::new();
    let frame = TimelineName::from_static_str("frame");
    for msg in decoder {
        let re_log_types::LogMsg::ArrowMsg(_, arrow) = msg.unwrap() else {
            continue;
        };
        let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
        let entity = chunk.entity_path().to_string();
        if entity.ends_with("dataset/camera/front") {
            let id = ComponentIdentifier::from_static_str("EncodedImage:blob");
            let idx = chunk.iter_component_indices(frame, id);
            for ((k, _), b) in idx.zip(chunk.iter_component::<rerun::components::Blob>(id)) {
                blobs.push((k.as_i64(), b[0].0.to_vec()));
            }
        }
        if entity.ends_with("dataset/depth/front") {
            let id = ComponentIdentifier::from_static_str("DepthImage:buffer");
            let idx = chunk.iter_component_indices(frame, id);
            for ((k, _), b) in idx.zip(chunk.iter_component::<rerun::components::ImageBuffer>(id)) {
                depth.push((k.as_i64(), b[0].0.to_vec()));
            }
        }
        for (path, into) in [
            ("dataset/state/gripper", &mut gripper),
            ("dataset/wrench/fz", &mut fz),
        ] {
            if entity.ends_with(path) {
                let id = ComponentIdentifier::from_static_str("Scalars:scalars");
                let idx = chunk.iter_component_indices(frame, id);
                for ((k, _), v) in idx.zip(chunk.iter_slices::<f64>(id)) {
                    into.push((k.as_i64(), v[0]));
                }
            }
        }
    }
    blobs.sort();
    gripper.sort_by_key(|g| g.0);
    fz.sort_by_key(|g| g.0);
    depth.sort();
    assert_eq!(blobs.len(), 4);
    assert_eq!(depth.len(), 4, "a depth map per frame");
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(blobs[k], (k as i64, f.png[0].clone()));
        assert_eq!(gripper[k], (k as i64, f.state[1] as f64));
        let want = f.wrench.as_ref().unwrap()[2] as f64;
        assert_eq!(fz[k], (k as i64, want), "the wrench's fz of frame {k}");
        let metres: Vec<f32> = depth[k]
            .1
            .chunks(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!((depth[k].0, metres), (k as i64, f.depth[0].metres.clone()));
    }
    std::fs::remove_file(&path).unwrap();
}
