//! Camera frame preparation: OpenCV-compatible bilinear resize, normalisation and center crop.

use ml_worker::image::RgbImage;
use ml_worker::normalize::ImageNorm;

fn pattern(w: usize, h: usize) -> RgbImage {
    let mut s = 0x2545F491u32;
    let data = (0..w * h * 3)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 24) as u8
        })
        .collect();
    RgbImage::new(w, h, data).unwrap()
}

#[test]
fn an_exact_4x_reduction_is_opencvs_rounded_2x2_mean() {
    let src = pattern(640, 480);
    let dst = src.resize_linear(160, 120);
    let px = |x: usize, y: usize, c: usize| src.data[(y * 640 + x) * 3 + c] as u32;
    for y in 0..120 {
        for x in 0..160 {
            for c in 0..3 {
                let want = (px(4 * x + 1, 4 * y + 1, c)
                    + px(4 * x + 2, 4 * y + 1, c)
                    + px(4 * x + 1, 4 * y + 2, c)
                    + px(4 * x + 2, 4 * y + 2, c)
                    + 2)
                    >> 2;
                assert_eq!(
                    dst.data[(y * 160 + x) * 3 + c] as u32,
                    want,
                    "({x}, {y}, {c})"
                );
            }
        }
    }
}

#[test]
fn other_scales_interpolate_between_neighbours_and_keep_constants() {
    let flat = RgbImage::new(37, 23, vec![77; 37 * 23 * 3]).unwrap();
    assert!(flat.resize_linear(50, 11).data.iter().all(|v| *v == 77));
    let src = pattern(37, 23);
    let dst = src.resize_linear(50, 11);
    let (lo, hi) = (
        *src.data.iter().min().unwrap(),
        *src.data.iter().max().unwrap(),
    );
    assert!(dst.data.iter().all(|v| (lo..=hi).contains(v)));
    assert_eq!(src.resize_linear(37, 23), src, "same size is the identity");
}

#[test]
fn crop_is_centred_and_normalised_as_each_format_defines() {
    let src = pattern(160, 120);
    let t = src
        .to_tensor((160, 120), (96, 128), &ImageNorm::MinusOneToOne)
        .unwrap();
    assert_eq!(t.dims(), &[1, 3, 96, 128]);
    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // Channel 1, crop row 0, column 0 is source pixel (16, 12).
    let s = src.data[(12 * 160 + 16) * 3 + 1] as f32;
    assert!((v[96 * 128] - (s / 255.0 * 2.0 - 1.0)).abs() < 1e-6);
    let t = src
        .to_tensor((160, 120), (96, 128), &ImageNorm::IMAGENET)
        .unwrap();
    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!((v[96 * 128] - (s / 255.0 - 0.456) / 0.224).abs() < 1e-5);
    assert!(
        src.to_tensor((160, 120), (130, 128), &ImageNorm::MinusOneToOne)
            .is_err()
    );
    assert!(RgbImage::new(4, 4, vec![0; 10]).is_err());
}
