//! A camera frame of any size taken to the policy's image size: a crop of the source (by default
//! the largest centred one with the policy image's aspect ratio) scaled to the policy's width and
//! height, with the pinhole intrinsics adjusted to match.
//!
//! What it is for: one transform that recording, training, `flowactor run` and `flowactor eval`
//! all apply, so a policy trained at 128x128 on frames recorded at 640x480 sees at deployment
//! exactly the pixels and rays it was trained on. Colour is averaged over each destination
//! pixel's footprint (a box filter: no aliasing when shrinking); depth is sampled at the source
//! pixel nearest each destination pixel's centre, never averaged, so an object's edge does not
//! become a row of points floating between the object and the background.
//!
//! What it must never do: allocate (the runtime calls it inside `Policy::step`), read outside the
//! source, or round differently in one caller than in another (every caller goes through
//! [`Resample`]).

use super::{DepthImage, GeometryError, check_len};

/// A rectangle of source pixels: columns `x..x + width`, rows `y..y + height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

/// How one camera's frames become the policy's images.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resample {
    src: [usize; 2],
    crop: Crop,
    dst: [usize; 2],
    /// Source pixels per destination pixel, along x and y.
    scale: [f64; 2],
}

impl Resample {
    /// The largest crop of `src` (width, height) centred in it with the aspect ratio of `dst`,
    /// scaled to `dst`. A source of the destination's size is left as it is.
    pub fn centred(src: [usize; 2], dst: [usize; 2]) -> Result<Self, GeometryError> {
        let ([sw, sh], [dw, dh]) = (src, dst);
        if sw == 0 || sh == 0 || dw == 0 || dh == 0 {
            return Err(GeometryError::Resample { reason: "an image side of 0 pixels" });
        }
        // Widths and heights as u128 products: exact for any size, no float rounding in the crop.
        let (cw, ch) = if (sw as u128) * (dh as u128) > (sh as u128) * (dw as u128) {
            // The source is wider than the destination's aspect: full height, centred columns.
            (((sh as u128 * dw as u128 + dh as u128 / 2) / dh as u128) as usize, sh)
        } else {
            (sw, ((sw as u128 * dh as u128 + dw as u128 / 2) / dw as u128) as usize)
        };
        let (cw, ch) = (cw.clamp(1, sw), ch.clamp(1, sh));
        Self::with_crop(src, Crop { x: (sw - cw) / 2, y: (sh - ch) / 2, width: cw, height: ch }, dst)
    }

    /// `crop` of `src` (width, height) scaled to `dst` (width, height).
    pub fn with_crop(src: [usize; 2], crop: Crop, dst: [usize; 2]) -> Result<Self, GeometryError> {
        if dst[0] == 0 || dst[1] == 0 || crop.width == 0 || crop.height == 0 {
            return Err(GeometryError::Resample { reason: "an image side of 0 pixels" });
        }
        if crop.x.checked_add(crop.width).is_none_or(|e| e > src[0])
            || crop.y.checked_add(crop.height).is_none_or(|e| e > src[1])
        {
            return Err(GeometryError::Resample { reason: "the crop reaches outside the source image" });
        }
        let scale = [crop.width as f64 / dst[0] as f64, crop.height as f64 / dst[1] as f64];
        Ok(Self { src, crop, dst, scale })
    }

    /// Whether the transform leaves every pixel where it is (the source is the destination).
    pub fn is_identity(&self) -> bool {
        self.src == self.dst && self.crop == Crop { x: 0, y: 0, width: self.src[0], height: self.src[1] }
    }

    pub fn crop(&self) -> Crop {
        self.crop
    }

    /// The source's width and height.
    pub fn source(&self) -> [usize; 2] {
        self.src
    }

    /// The destination's width and height.
    pub fn destination(&self) -> [usize; 2] {
        self.dst
    }

    /// The intrinsics `k` (row-major, of the source image) of the destination image. Pixel `i`
    /// is centred at coordinate `i` (the geometry core's convention), so destination pixel `j`
    /// is centred at source coordinate `x + (j + 0.5) s - 0.5`: `f' = f / s`,
    /// `c' = (c - x + 0.5) / s - 0.5`, per axis.
    pub fn intrinsics(&self, k: [[f32; 3]; 3]) -> [[f32; 3]; 3] {
        let mut out = k;
        let [sx, sy] = self.scale;
        let (x0, y0) = (self.crop.x as f64, self.crop.y as f64);
        out[0][0] = (f64::from(k[0][0]) / sx) as f32;
        out[0][1] = (f64::from(k[0][1]) / sx) as f32;
        out[0][2] = ((f64::from(k[0][2]) - x0 + 0.5) / sx - 0.5) as f32;
        out[1][1] = (f64::from(k[1][1]) / sy) as f32;
        out[1][2] = ((f64::from(k[1][2]) - y0 + 0.5) / sy - 0.5) as f32;
        out
    }

    /// The source pixels (along one axis) whose centres fall in destination pixel `j`'s
    /// footprint, as `lo..hi`; the one nearest its centre when the destination is finer than the
    /// source (upscaling).
    fn span(j: usize, origin: usize, len: usize, s: f64) -> (usize, usize) {
        let start = origin as f64 - 0.5 + j as f64 * s;
        let lo = (start.ceil().max(origin as f64) as usize).min(origin + len - 1);
        let hi = ((start + s).ceil() as usize).min(origin + len);
        if hi > lo {
            (lo, hi)
        } else {
            let nearest = Self::nearest(j, origin, len, s);
            (nearest, nearest + 1)
        }
    }

    /// The source pixel (along one axis) nearest destination pixel `j`'s centre.
    fn nearest(j: usize, origin: usize, len: usize, s: f64) -> usize {
        let centre = origin as f64 - 0.5 + (j as f64 + 0.5) * s;
        ((centre + 0.5).floor().max(origin as f64) as usize).min(origin + len - 1)
    }

    /// rgb8 `src` (the source's `height * width * 3` bytes) into rgb8 `dst` (the destination's),
    /// each destination pixel the rounded mean of the source pixels in its footprint.
    pub fn rgb(&self, src: &[u8], dst: &mut [u8]) -> Result<(), GeometryError> {
        let ([sw, sh], [dw, dh]) = (self.src, self.dst);
        check_len("source rgb image", sw * sh * 3, src.len())?;
        check_len("resampled rgb image", dw * dh * 3, dst.len())?;
        let c = self.crop;
        for v in 0..dh {
            let (r0, r1) = Self::span(v, c.y, c.height, self.scale[1]);
            for u in 0..dw {
                let (c0, c1) = Self::span(u, c.x, c.width, self.scale[0]);
                let mut sum = [0u32; 3];
                for row in r0..r1 {
                    for p in src[(row * sw + c0) * 3..(row * sw + c1) * 3].chunks_exact(3) {
                        sum[0] += u32::from(p[0]);
                        sum[1] += u32::from(p[1]);
                        sum[2] += u32::from(p[2]);
                    }
                }
                let n = ((r1 - r0) * (c1 - c0)) as u32;
                let out = &mut dst[(v * dw + u) * 3..(v * dw + u) * 3 + 3];
                for (o, s) in out.iter_mut().zip(sum) {
                    // n pixels of at most 255 each: the rounded mean is at most 255.
                    *o = ((s + n / 2) / n) as u8;
                }
            }
        }
        Ok(())
    }

    /// Depth `src` (the source's `height * width` pixels) into metres in `dst` (the
    /// destination's), each the source pixel nearest the destination pixel's centre, converted
    /// as unprojection converts it (millimetres times 1e-3, half floats widened), invalid pixels
    /// (0, NaN, out of range) passed on as they are for unprojection to judge.
    pub fn depth(&self, src: DepthImage<'_>, dst: &mut [f32]) -> Result<(), GeometryError> {
        let ([sw, sh], [dw, dh]) = (self.src, self.dst);
        check_len("source depth image", sw * sh, src.len())?;
        check_len("resampled depth image", dw * dh, dst.len())?;
        let c = self.crop;
        for v in 0..dh {
            let row = Self::nearest(v, c.y, c.height, self.scale[1]);
            for u in 0..dw {
                let i = row * sw + Self::nearest(u, c.x, c.width, self.scale[0]);
                dst[v * dw + u] = match src {
                    DepthImage::F32Metres(d) => d[i],
                    DepthImage::F16Metres(d) => d[i].to_f32(),
                    DepthImage::U16Millimetres(d) => f32::from(d[i]) * 1e-3,
                };
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_wide_frame_is_cropped_to_the_centre_square() {
        let r = Resample::centred([640, 480], [128, 128]).unwrap();
        assert_eq!(r.crop(), Crop { x: 80, y: 0, width: 480, height: 480 });
        let r = Resample::centred([480, 640], [128, 128]).unwrap();
        assert_eq!(r.crop(), Crop { x: 0, y: 80, width: 480, height: 480 });
        assert!(Resample::centred([128, 128], [128, 128]).unwrap().is_identity());
        assert!(Resample::centred([0, 480], [128, 128]).is_err());
        let outside = Crop { x: 600, y: 0, width: 100, height: 100 };
        assert!(Resample::with_crop([640, 480], outside, [64, 64]).is_err());
    }

    #[test]
    fn the_identity_copies_every_pixel() {
        let r = Resample::centred([5, 3], [5, 3]).unwrap();
        let rgb: Vec<u8> = (0..45).collect();
        let mut out = vec![0; 45];
        r.rgb(&rgb, &mut out).unwrap();
        assert_eq!(out, rgb);
        let depth: Vec<u16> = (0..15).map(|i| i * 100).collect();
        let mut d = vec![0.0; 15];
        r.depth(DepthImage::U16Millimetres(&depth), &mut d).unwrap();
        assert!(d.iter().zip(&depth).all(|(a, b)| *a == f32::from(*b) * 1e-3));
    }

    #[test]
    fn halving_averages_each_two_by_two_block() {
        let r = Resample::centred([4, 2], [2, 1]).unwrap();
        // Pixel values 10 * index, one channel replicated.
        let rgb: Vec<u8> = (0..8u8).flat_map(|i| [i * 10; 3]).collect();
        let mut out = vec![0; 6];
        r.rgb(&rgb, &mut out).unwrap();
        // Block 0: pixels 0, 1, 4, 5 -> mean 25; block 1: 2, 3, 6, 7 -> 45.
        assert_eq!(out, [25, 25, 25, 45, 45, 45]);
    }

    #[test]
    fn a_point_projects_to_the_same_place_before_and_after() {
        // A ray through the source at (u, v) meets the destination where the adjusted
        // intrinsics put it: the mapping pixel centre -> pixel centre is affine and exact.
        let r = Resample::centred([640, 480], [128, 128]).unwrap();
        let k = [[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]];
        let k2 = r.intrinsics(k);
        for &(x, y) in &[(0.0f64, 0.0f64), (0.1, -0.05), (-0.2, 0.15)] {
            let (u, v) = (600.0 * x + 319.5, 600.0 * y + 239.5);
            let (u2, v2) =
                (f64::from(k2[0][0]) * x + f64::from(k2[0][2]), f64::from(k2[1][1]) * y + f64::from(k2[1][2]));
            // Destination pixel j is centred at source 80 + (j + 0.5) * 3.75 - 0.5.
            assert!((80.0 + (u2 + 0.5) * 3.75 - 0.5 - u).abs() < 1e-3, "{u} {u2}");
            assert!(((v2 + 0.5) * 3.75 - 0.5 - v).abs() < 1e-3, "{v} {v2}");
        }
        // The optical centre stays at the image centre.
        assert!((k2[0][2] - 63.5).abs() < 1e-4 && (k2[1][2] - 63.5).abs() < 1e-4, "{k2:?}");
    }

    #[test]
    fn depth_is_never_averaged_across_an_edge() {
        // Left half at 0.5 m, right half at 2 m: every resampled pixel is one or the other.
        let (w, h) = (640, 480);
        let depth: Vec<f32> = (0..w * h).map(|i| if i % w < w / 2 { 0.5 } else { 2.0 }).collect();
        let r = Resample::centred([w, h], [128, 128]).unwrap();
        let mut d = vec![0.0; 128 * 128];
        r.depth(DepthImage::F32Metres(&depth), &mut d).unwrap();
        assert!(d.iter().all(|&x| x == 0.5 || x == 2.0));
        assert_eq!(d.iter().filter(|&&x| x == 0.5).count(), 64 * 128);
    }

    #[test]
    fn upscaling_repeats_the_nearest_pixel() {
        let r = Resample::centred([2, 2], [4, 4]).unwrap();
        let rgb: Vec<u8> = (0..4u8).flat_map(|i| [i; 3]).collect();
        let mut out = vec![9; 48];
        r.rgb(&rgb, &mut out).unwrap();
        let grey: Vec<u8> = out.chunks(3).map(|p| p[0]).collect();
        assert_eq!(grey, [0, 0, 1, 1, 0, 0, 1, 1, 2, 2, 3, 3, 2, 2, 3, 3]);
    }
}
