//! A small deterministic rasterizer for the known primitives (boxes, cylinders): flat-shaded faces, near-plane
//! clipping and a z-buffer. It replaces a ray cast per pixel through rapier's query pipeline, which costs roughly
//! 0.6 ms per 64×64 frame; rasterizing the ~20 primitives of a scene is an order of magnitude cheaper.

use crate::world::{Shape, World};
use rapier3d::prelude::*;
use routerlt_core::Image;

/// A pinhole camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Eye position (world).
    pub eye: Vector,
    /// Point looked at (world).
    pub target: Vector,
    /// Up hint (world).
    pub up: Vector,
    /// Vertical field of view, radians.
    pub fov_y: f32,
}

/// Number of segments of a cylinder's side.
const CYL_SEGMENTS: usize = 14;
const NEAR: f32 = 0.004;

/// Reusable render buffers (no allocation per frame after the first).
#[derive(Default)]
pub struct Renderer {
    depth: Vec<f32>,
    faces: Vec<Face>,
}

#[derive(Clone, Copy)]
struct Face {
    n: usize,
    v: [Vector; CYL_SEGMENTS],
    normal: Vector,
    color: [f32; 3],
}

impl Face {
    fn new(pts: &[Vector], normal: Vector, color: [f32; 3]) -> Self {
        let mut v = [Vector::ZERO; CYL_SEGMENTS];
        v[..pts.len()].copy_from_slice(pts);
        Self { n: pts.len(), v, normal, color }
    }
}

const LIGHT: Vector = Vector::new(0.32, -0.48, 0.82);

impl Renderer {
    /// Render `world` through `cam` into a `size`×`size` RGB image named `name`.
    pub fn render(&mut self, world: &World, cam: &Camera, size: u32, name: &str) -> Image {
        let s = size as usize;
        let mut rgb = vec![0u8; s * s * 3];
        // Background: a soft wall-to-floor gradient, so empty space is not mistaken for an object.
        for y in 0..s {
            let t = y as f32 / s as f32;
            let c = [0.62 - 0.12 * t, 0.66 - 0.12 * t, 0.72 - 0.1 * t];
            for x in 0..s {
                let i = (y * s + x) * 3;
                for k in 0..3 {
                    rgb[i + k] = to_u8(c[k]);
                }
            }
        }
        self.depth.clear();
        self.depth.resize(s * s, 0.0);
        self.collect(world);

        let f = (cam.target - cam.eye).normalize();
        let r = f.cross(cam.up).normalize();
        let u = r.cross(f);
        let focal = (s as f32 / 2.0) / (cam.fov_y / 2.0).tan();
        let half = s as f32 / 2.0;
        let light = LIGHT.normalize();
        let faces = std::mem::take(&mut self.faces);
        for face in &faces {
            // Back-face culling.
            if face.normal.dot(face.v[0] - cam.eye) >= 0.0 {
                continue;
            }
            let shade = 0.42 + 0.58 * face.normal.dot(light).max(0.0);
            let col = [to_u8(face.color[0] * shade), to_u8(face.color[1] * shade), to_u8(face.color[2] * shade)];
            // To view space, then clip against the near plane (Sutherland–Hodgman on a convex polygon).
            let mut view = [Vector::ZERO; CYL_SEGMENTS + 2];
            let mut n = 0;
            let to_view = |p: Vector| {
                let d = p - cam.eye;
                Vector::new(d.dot(r), d.dot(u), d.dot(f))
            };
            for i in 0..face.n {
                let a = to_view(face.v[i]);
                let b = to_view(face.v[(i + 1) % face.n]);
                let ina = a.z >= NEAR;
                let inb = b.z >= NEAR;
                if ina {
                    view[n] = a;
                    n += 1;
                }
                if ina != inb && n < view.len() {
                    let t = (NEAR - a.z) / (b.z - a.z);
                    view[n] = a + (b - a) * t;
                    n += 1;
                }
            }
            if n < 3 {
                continue;
            }
            let mut scr = [[0.0f32; 3]; CYL_SEGMENTS + 2];
            for i in 0..n {
                let p = view[i];
                scr[i] = [half + focal * p.x / p.z, half - focal * p.y / p.z, 1.0 / p.z];
            }
            for i in 1..n - 1 {
                raster_tri(&mut rgb, &mut self.depth, s, scr[0], scr[i], scr[i + 1], col);
            }
        }
        self.faces = faces;
        Image { name: name.to_string(), width: size, height: size, rgb }
    }

    fn collect(&mut self, world: &World) {
        self.faces.clear();
        for vis in &world.visuals {
            let pose = *world.phys.bodies[vis.body].position() * vis.local;
            match vis.shape {
                Shape::Cuboid(h) => {
                    let c = |sx: f32, sy: f32, sz: f32| pose * Vector::new(sx * h.x, sy * h.y, sz * h.z);
                    let quads: [([f32; 3], [[f32; 3]; 4]); 6] = [
                        ([1., 0., 0.], [[1., -1., -1.], [1., 1., -1.], [1., 1., 1.], [1., -1., 1.]]),
                        ([-1., 0., 0.], [[-1., 1., -1.], [-1., -1., -1.], [-1., -1., 1.], [-1., 1., 1.]]),
                        ([0., 1., 0.], [[1., 1., -1.], [-1., 1., -1.], [-1., 1., 1.], [1., 1., 1.]]),
                        ([0., -1., 0.], [[-1., -1., -1.], [1., -1., -1.], [1., -1., 1.], [-1., -1., 1.]]),
                        ([0., 0., 1.], [[-1., -1., 1.], [1., -1., 1.], [1., 1., 1.], [-1., 1., 1.]]),
                        ([0., 0., -1.], [[-1., 1., -1.], [1., 1., -1.], [1., -1., -1.], [-1., -1., -1.]]),
                    ];
                    for (nrm, q) in quads {
                        let pts = q.map(|p| c(p[0], p[1], p[2]));
                        let normal = pose.rotation * Vector::from(nrm);
                        self.faces.push(Face::new(&pts, normal, vis.color));
                    }
                }
                Shape::Cylinder(rad, hh) => {
                    let ring = |z: f32| {
                        let mut v = [Vector::ZERO; CYL_SEGMENTS];
                        for (i, p) in v.iter_mut().enumerate() {
                            let a = i as f32 * std::f32::consts::TAU / CYL_SEGMENTS as f32;
                            *p = pose * Vector::new(rad * a.cos(), rad * a.sin(), z);
                        }
                        v
                    };
                    let top = ring(hh);
                    let bot = ring(-hh);
                    // Caps get a lighter tint so a can's lid reads as a lid.
                    let lid = [vis.color[0] * 0.8 + 0.15, vis.color[1] * 0.8 + 0.15, vis.color[2] * 0.8 + 0.15];
                    self.faces.push(Face::new(&top, pose.rotation * Vector::Z, lid));
                    let mut rb = bot;
                    rb.reverse();
                    self.faces.push(Face::new(&rb, pose.rotation * -Vector::Z, vis.color));
                    for i in 0..CYL_SEGMENTS {
                        let j = (i + 1) % CYL_SEGMENTS;
                        let a = (i as f32 + 0.5) * std::f32::consts::TAU / CYL_SEGMENTS as f32;
                        let normal = pose.rotation * Vector::new(a.cos(), a.sin(), 0.0);
                        self.faces.push(Face::new(&[bot[i], bot[j], top[j], top[i]], normal, vis.color));
                    }
                }
            }
        }
    }
}

fn to_u8(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// Rasterize one screen-space triangle (x, y, 1/z) with a z-buffer holding 1/z (larger = nearer).
fn raster_tri(rgb: &mut [u8], depth: &mut [f32], s: usize, a: [f32; 3], b: [f32; 3], c: [f32; 3], col: [u8; 3]) {
    let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    if area.abs() < 1e-9 {
        return;
    }
    let sf = s as f32;
    let x0 = a[0].min(b[0]).min(c[0]).floor().max(0.0) as usize;
    let y0 = a[1].min(b[1]).min(c[1]).floor().max(0.0) as usize;
    let x1 = (a[0].max(b[0]).max(c[0]).ceil().min(sf)) as usize;
    let y1 = (a[1].max(b[1]).max(c[1]).ceil().min(sf)) as usize;
    let inv = 1.0 / area;
    for y in y0..y1 {
        let py = y as f32 + 0.5;
        for x in x0..x1 {
            let px = x as f32 + 0.5;
            let w0 = ((b[0] - px) * (c[1] - py) - (b[1] - py) * (c[0] - px)) * inv;
            let w1 = ((c[0] - px) * (a[1] - py) - (c[1] - py) * (a[0] - px)) * inv;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let iz = w0 * a[2] + w1 * b[2] + w2 * c[2];
            let i = y * s + x;
            if iz > depth[i] {
                depth[i] = iz;
                rgb[i * 3..i * 3 + 3].copy_from_slice(&col);
            }
        }
    }
}

/// Why [`encode_png_side_by_side`] could not encode its images.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    /// The slice of images was empty.
    #[error("no images to encode")]
    NoImages,
    /// Side by side needs one height; `index` is the first image whose height differs from the first image's.
    #[error("images differ in height: image {index} is {height} px high, image 0 is {first} px")]
    HeightsDiffer {
        /// The first image's height.
        first: u32,
        /// The index of the first image of another height.
        index: usize,
        /// Its height.
        height: u32,
    },
    /// The PNG encoder failed.
    #[error("PNG encoding: {0}")]
    Encoding(#[from] png::EncodingError),
}

/// Encode one or more images side by side as a PNG (all must share the same height).
pub fn encode_png_side_by_side(images: &[Image]) -> Result<Vec<u8>, PngError> {
    let h = images.first().map(|i| i.height).ok_or(PngError::NoImages)?;
    if let Some((index, i)) = images.iter().enumerate().find(|(_, i)| i.height != h) {
        return Err(PngError::HeightsDiffer { first: h, index, height: i.height });
    }
    let w: u32 = images.iter().map(|i| i.width).sum();
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let mut x0 = 0usize;
    for img in images {
        for y in 0..h as usize {
            let src = &img.rgb[y * img.width as usize * 3..(y + 1) * img.width as usize * 3];
            let dst = (y * w as usize + x0) * 3;
            buf[dst..dst + src.len()].copy_from_slice(src);
        }
        x0 += img.width as usize;
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header()?;
        wr.write_image_data(&buf)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn side_by_side_needs_images_of_one_height_and_says_which_differs() {
        assert!(matches!(encode_png_side_by_side(&[]), Err(PngError::NoImages)));
        let (a, b) = (Image::black("a", 4, 3), Image::black("b", 5, 2));
        let e = encode_png_side_by_side(&[a.clone(), a.clone(), b]).unwrap_err();
        assert!(matches!(e, PngError::HeightsDiffer { first: 3, index: 2, height: 2 }), "{e}");
        let png = encode_png_side_by_side(&[a.clone(), a]).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
}
