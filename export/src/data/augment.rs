//! 3DFA's training augmentation: a random zoom per camera image (kornia `RandomAffine` with
//! scale only, reflection padding), applied with the same warp to the RGB image and to its
//! world point map so that pixels and points stay aligned. It is a 2D image warp, not a 3D
//! transform (mirrored points at the borders are what the official code trains on too).
//!
//! Only training batches are augmented; this must never run at validation or inference.

/// Zooms `planes` (each `h * w`, row-major) by `scale` about the image centre, in place.
/// `scratch` must hold `h * w` values. Bilinear sampling, reflection at the borders.
pub fn zoom(planes: &mut [&mut [f32]], h: usize, w: usize, scale: f32, scratch: &mut Vec<f32>) {
    let (cx, cy) = ((w as f32 - 1.0) * 0.5, (h as f32 - 1.0) * 0.5);
    let inv = 1.0 / scale;
    // Source taps per column and row (the warp is separable).
    let taps = |n: usize, c: f32| -> Vec<(usize, usize, f32)> {
        (0..n)
            .map(|i| {
                let s = reflect(c + (i as f32 - c) * inv, n);
                let i0 = (s.floor() as usize).min(n - 1);
                let i1 = (i0 + 1).min(n - 1);
                (i0, i1, s - i0 as f32)
            })
            .collect()
    };
    let xs = taps(w, cx);
    let ys = taps(h, cy);
    scratch.resize(h * w, 0.0);
    for plane in planes.iter_mut() {
        for (v, &(y0, y1, ly)) in ys.iter().enumerate() {
            for (u, &(x0, x1, lx)) in xs.iter().enumerate() {
                let p = |y: usize, x: usize| plane[y * w + x];
                let top = (1.0 - lx) * p(y0, x0) + lx * p(y0, x1);
                let bottom = (1.0 - lx) * p(y1, x0) + lx * p(y1, x1);
                scratch[v * w + u] = (1.0 - ly) * top + ly * bottom;
            }
        }
        plane.copy_from_slice(&scratch[..h * w]);
    }
}

/// Reflects coordinate `s` into `[0, n - 1]`.
fn reflect(s: f32, n: usize) -> f32 {
    let max = (n - 1) as f32;
    if max <= 0.0 {
        return 0.0;
    }
    let period = 2.0 * max;
    let m = s.rem_euclid(period);
    if m > max { period - m } else { m }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_scale_is_the_identity_and_zoom_keeps_the_centre() {
        let (h, w) = (9, 7);
        let orig: Vec<f32> = (0..h * w).map(|i| (i * 37 % 11) as f32).collect();
        let mut a = orig.clone();
        let mut scratch = Vec::new();
        zoom(&mut [&mut a], h, w, 1.0, &mut scratch);
        assert_eq!(a, orig);
        let mut b = orig.clone();
        zoom(&mut [&mut b], h, w, 1.25, &mut scratch);
        assert_eq!(b[4 * w + 3], orig[4 * w + 3], "the centre pixel does not move");
        assert_ne!(b, orig);
    }

    #[test]
    fn reflection_stays_inside() {
        for s in [-3.5f32, -0.2, 0.0, 4.0, 6.7, 13.0] {
            let r = reflect(s, 7);
            assert!((0.0..=6.0).contains(&r), "{s} -> {r}");
        }
    }
}
