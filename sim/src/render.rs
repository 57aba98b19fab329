//! The simulator's head camera: a wgpu renderer for lit boxes, read back to RGBA, and the JPEG
//! encoder that turns frames into what the Unitree image server sends.
//!
//! The renderer is offscreen and backend-agnostic: Vulkan where a driver is present, GL through
//! EGL otherwise (Mesa llvmpipe renders on the CPU on a machine without a GPU), Metal or DX12 on
//! other systems; `WGPU_BACKEND=gl|vulkan` picks one. It knows nothing about doors: it draws a
//! [`Scene`] of oriented boxes (one instanced unit cube) with one directional light and an ambient
//! term, through a pinhole camera with the head RealSense's colour field of view, into a
//! 480×640 sRGB target. Everything it needs per frame (instance and uniform buffers, the target,
//! the readback buffer, the RGBA output) is allocated once.

use std::time::Duration;

use rapier3d::glamx::{Mat3, Mat4, Quat, Vec3, Vec4};

/// Frame width, px (the head RealSense colour stream as the G1 ACT deployment configures it).
pub const WIDTH: u32 = 640;
/// Frame height, px.
pub const HEIGHT: u32 = 480;
/// Horizontal field of view, rad (the D435i colour camera's 69°).
pub const HFOV: f32 = 1.2;
/// Near and far planes, m.
const NEAR: f32 = 0.03;
const FAR: f32 = 30.0;
/// JPEG quality: OpenCV's `imencode` default, which the image server uses.
pub const JPEG_QUALITY: u8 = 95;
/// Boxes the instance buffer holds before it is regrown.
const INITIAL_BLOCKS: usize = 64;
/// The longest a frame may take on the device before the renderer reports it lost.
const FRAME_TIMEOUT: Duration = Duration::from_secs(5);
const FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// What a box belongs to (the renderer ignores it; tests and masks use it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Part {
    /// Floor, walls, frame.
    Room,
    /// The door slab.
    Door,
    /// The lever handle and its rose.
    Handle,
    /// The robot's own body.
    Robot,
}

/// One solid box: centre, orientation, half extents (m), and colour (sRGB, 0–1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Block {
    /// World position of the centre.
    pub center: Vec3,
    /// World orientation.
    pub rotation: Quat,
    /// Half extents along the box's own axes.
    pub half: Vec3,
    /// sRGB colour.
    pub color: [f32; 3],
    /// What it is.
    pub part: Part,
}

impl Block {
    /// A box of half thickness `radius` from `a` to `b` (a limb, a spindle).
    pub fn segment(part: Part, a: Vec3, b: Vec3, radius: f32, color: [f32; 3]) -> Block {
        let d = b - a;
        let len = d.length();
        let rotation = if len > 1e-6 { Quat::from_rotation_arc(Vec3::Z, d / len) } else { Quat::IDENTITY };
        Block { center: (a + b) * 0.5, rotation, half: Vec3::new(radius, radius, len * 0.5), color, part }
    }
}

/// What the camera sees: its pose, the light and the boxes.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Camera position (world).
    pub eye: Vec3,
    /// Camera orientation: it looks along its local +x with +z up (the robot's convention).
    pub rotation: Quat,
    /// Direction towards the light (world), any length.
    pub light_dir: Vec3,
    /// Directional light intensity (≈1).
    pub light: f32,
    /// Ambient light (≈0.3).
    pub ambient: f32,
    /// Background (sRGB).
    pub sky: [f32; 3],
    /// The boxes.
    pub blocks: Vec<Block>,
}

impl Default for Scene {
    fn default() -> Scene {
        Scene {
            eye: Vec3::ZERO,
            rotation: Quat::IDENTITY,
            light_dir: Vec3::Z,
            light: 1.0,
            ambient: 0.3,
            sky: [0.6, 0.62, 0.65],
            blocks: Vec::with_capacity(INITIAL_BLOCKS),
        }
    }
}

impl Scene {
    /// World → clip transform (wgpu conventions: right-handed, depth 0–1).
    pub fn view_proj(&self) -> Mat4 {
        // Camera axes (x forward, y left, z up) → eye axes (x right, y up, looking down −z).
        let axes = Mat4::from_mat3(Mat3::from_cols(Vec3::new(0.0, 0.0, -1.0), Vec3::new(-1.0, 0.0, 0.0), Vec3::Y));
        let view = axes * Mat4::from_rotation_translation(self.rotation, self.eye).inverse();
        let aspect = WIDTH as f32 / HEIGHT as f32;
        let vfov = 2.0 * ((HFOV * 0.5).tan() / aspect).atan();
        rapier3d::glamx::glam::camera::rh::proj::directx::perspective(vfov, aspect, NEAR, FAR) * view
    }

    /// Where a world point lands in the image (pixels, origin top-left), if in front of the camera
    /// and inside the frame.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32)> {
        let c = self.view_proj() * p.extend(1.0);
        if c.w <= NEAR {
            return None;
        }
        let (x, y) = (c.x / c.w, c.y / c.w);
        let (u, v) = ((x + 1.0) * 0.5 * WIDTH as f32, (1.0 - y) * 0.5 * HEIGHT as f32);
        ((0.0..WIDTH as f32).contains(&u) && (0.0..HEIGHT as f32).contains(&v)).then_some((u, v))
    }
}

/// Why the camera cannot render.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No adapter on any backend.
    #[error(
        "no graphics adapter for the simulator's camera ({0}); on Linux install Mesa (Debian: libegl1 libegl-mesa0 \
         libgl1-mesa-dri, or mesa-vulkan-drivers), or set WGPU_BACKEND=gl|vulkan"
    )]
    NoAdapter(String),
    /// The adapter refused a device.
    #[error("the graphics adapter {adapter} refused a device: {source}")]
    Device {
        /// Adapter name and backend.
        adapter: String,
        /// wgpu's reason.
        source: wgpu::RequestDeviceError,
    },
    /// Reading the frame back failed or timed out.
    #[error("reading the rendered frame back failed: {0}")]
    Readback(String),
    /// JPEG encoding failed.
    #[error("JPEG encoding failed: {0}")]
    Jpeg(#[from] stageact_jpeg::EncodingError),
}

const SHADER: &str = r"
struct Frame {
    view_proj: mat4x4<f32>,
    light_dir: vec4<f32>,
    // x: directional intensity, y: ambient
    light: vec4<f32>,
};
@group(0) @binding(0) var<uniform> frame: Frame;

struct VertexIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) m0: vec4<f32>,
    @location(3) m1: vec4<f32>,
    @location(4) m2: vec4<f32>,
    @location(5) m3: vec4<f32>,
    @location(6) color: vec4<f32>,
};

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) color: vec3<f32>,
};

@vertex
fn vs_main(v: VertexIn) -> VertexOut {
    let model = mat4x4<f32>(v.m0, v.m1, v.m2, v.m3);
    // The model matrix is rotation × scale and the cube's normals are axis-aligned, so the world
    // normal is the rotation (the normalised columns) applied to the cube normal.
    let r = mat3x3<f32>(normalize(v.m0.xyz), normalize(v.m1.xyz), normalize(v.m2.xyz));
    let n = normalize(r * v.normal);
    let l = normalize(frame.light_dir.xyz);
    let diffuse = max(dot(n, l), 0.0) * frame.light.x;
    // A little sky light from above so vertical faces are not flat.
    let ambient = frame.light.y * (0.85 + 0.15 * n.z);
    var out: VertexOut;
    out.clip = frame.view_proj * model * vec4<f32>(v.position, 1.0);
    out.color = v.color.rgb * (ambient + diffuse * (1.0 - frame.light.y));
    return out;
}

@fragment
fn fs_main(v: VertexOut) -> @location(0) vec4<f32> {
    return vec4<f32>(v.color, 1.0);
}
";

/// Per-vertex: position, normal.
const VERTEX_FLOATS: usize = 6;
/// Per-instance: model matrix columns, colour.
const INSTANCE_FLOATS: usize = 20;

/// The unit cube [-1, 1]³: 24 vertices (flat normals), 36 indices, counter-clockwise from outside.
fn cube() -> (Vec<f32>, Vec<u16>) {
    let mut vertices = Vec::with_capacity(24 * VERTEX_FLOATS);
    let mut indices = Vec::with_capacity(36);
    for axis in 0..3 {
        for sign in [1.0f32, -1.0] {
            let mut n = [0.0f32; 3];
            n[axis] = sign;
            let n = Vec3::from(n);
            let mut u = Vec3::ZERO;
            u[(axis + 1) % 3] = 1.0;
            let mut v = Vec3::ZERO;
            v[(axis + 2) % 3] = 1.0;
            // u × v = +axis; flip the pair on the negative face so each face winds outward.
            let (u, v) = if sign > 0.0 { (u, v) } else { (v, u) };
            let base = (vertices.len() / VERTEX_FLOATS) as u16;
            for p in [n - u - v, n + u - v, n + u + v, n - u + v] {
                vertices.extend_from_slice(&[p.x, p.y, p.z, n.x, n.y, n.z]);
            }
            indices.extend_from_slice(&[base, base + 1, base + 2, base, base + 2, base + 3]);
        }
    }
    (vertices, indices)
}

fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) }
}

/// The offscreen renderer. Create it on the thread that renders (GL contexts are per thread).
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter: String,
    pipeline: wgpu::RenderPipeline,
    bind_group: wgpu::BindGroup,
    uniforms: wgpu::Buffer,
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    index_count: u32,
    instances: wgpu::Buffer,
    instance_capacity: usize,
    instance_data: Vec<f32>,
    color_view: wgpu::TextureView,
    color: wgpu::Texture,
    depth_view: wgpu::TextureView,
    readback: wgpu::Buffer,
    padded_row: u32,
    rgba: Vec<u8>,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer").field("adapter", &self.adapter).finish_non_exhaustive()
    }
}

impl Renderer {
    /// Opens an adapter and builds the pipeline and buffers.
    pub fn new() -> Result<Renderer, RenderError> {
        let desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        let backends = desc.backends;
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::default(),
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| RenderError::NoAdapter(format!("backends {backends:?}: {e}")))?;
        let info = adapter.get_info();
        let name = format!("{} ({:?})", info.name, info.backend);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("sim-camera"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits::downlevel_webgl2_defaults().using_resolution(adapter.limits()),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|source| RenderError::Device { adapter: name.clone(), source })?;

        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("boxes"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("frame"),
            size: 96,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("frame"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("frame"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: uniforms.as_entire_binding() }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("boxes"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let vertex_attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];
        let instance_attributes = wgpu::vertex_attr_array![
            2 => Float32x4, 3 => Float32x4, 4 => Float32x4, 5 => Float32x4, 6 => Float32x4
        ];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("boxes"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                buffers: &[
                    Some(wgpu::VertexBufferLayout {
                        array_stride: (VERTEX_FLOATS * 4) as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &vertex_attributes,
                    }),
                    Some(wgpu::VertexBufferLayout {
                        array_stride: (INSTANCE_FLOATS * 4) as u64,
                        step_mode: wgpu::VertexStepMode::Instance,
                        attributes: &instance_attributes,
                    }),
                ],
            },
            primitive: wgpu::PrimitiveState {
                cull_mode: Some(wgpu::Face::Back),
                front_face: wgpu::FrontFace::Ccw,
                ..wgpu::PrimitiveState::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: wgpu::StencilState::default(),
                bias: wgpu::DepthBiasState::default(),
            }),
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: FORMAT,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });

        let (cube_vertices, cube_indices) = cube();
        let vertices = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("cube vertices"),
            size: (cube_vertices.len() * 4) as u64,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        queue.write_buffer(&vertices, 0, bytemuck::cast_slice(&cube_vertices));
        let indices = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("cube indices"),
            size: (cube_indices.len() * 2) as u64,
            usage: wgpu::BufferUsages::INDEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        queue.write_buffer(&indices, 0, bytemuck::cast_slice(&cube_indices));

        let size = wgpu::Extent3d { width: WIDTH, height: HEIGHT, depth_or_array_layers: 1 };
        let texture = |label, format, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let color = texture("color", FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC);
        let depth = texture("depth", DEPTH_FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT);
        let padded_row = (WIDTH * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: u64::from(padded_row * HEIGHT),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(Renderer {
            color_view: color.create_view(&wgpu::TextureViewDescriptor::default()),
            depth_view: depth.create_view(&wgpu::TextureViewDescriptor::default()),
            color,
            instances: Self::instance_buffer(&device, INITIAL_BLOCKS),
            instance_capacity: INITIAL_BLOCKS,
            instance_data: Vec::with_capacity(INITIAL_BLOCKS * INSTANCE_FLOATS),
            device,
            queue,
            adapter: name,
            pipeline,
            bind_group,
            uniforms,
            vertices,
            indices,
            index_count: cube_indices.len() as u32,
            readback,
            padded_row,
            rgba: vec![0; (WIDTH * HEIGHT * 4) as usize],
        })
    }

    fn instance_buffer(device: &wgpu::Device, blocks: usize) -> wgpu::Buffer {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("instances"),
            size: (blocks * INSTANCE_FLOATS * 4) as u64,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    fn ensure_capacity(&mut self, blocks: usize) {
        if blocks > self.instance_capacity {
            self.instance_capacity = blocks.next_power_of_two();
            self.instances = Self::instance_buffer(&self.device, self.instance_capacity);
        }
    }

    /// The adapter in use, e.g. `llvmpipe (LLVM 19.1.7, 256 bits) (Gl)`.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// Renders `scene` and returns the frame as tightly packed RGBA rows (sRGB), top row first.
    pub fn render(&mut self, scene: &Scene) -> Result<&[u8], RenderError> {
        self.ensure_capacity(scene.blocks.len());
        self.instance_data.clear();
        for b in &scene.blocks {
            let m = Mat4::from_scale_rotation_translation(b.half, b.rotation, b.center);
            self.instance_data.extend_from_slice(&m.to_cols_array());
            let c = b.color.map(srgb_to_linear);
            self.instance_data.extend_from_slice(&[c[0], c[1], c[2], 1.0]);
        }
        let mut frame = [0.0f32; 24];
        frame[..16].copy_from_slice(&scene.view_proj().to_cols_array());
        frame[16..20].copy_from_slice(&scene.light_dir.normalize_or(Vec3::Z).extend(0.0).to_array());
        frame[20..24].copy_from_slice(&Vec4::new(scene.light, scene.ambient.clamp(0.0, 1.0), 0.0, 0.0).to_array());
        self.queue.write_buffer(&self.uniforms, 0, bytemuck::cast_slice(&frame));
        if !self.instance_data.is_empty() {
            self.queue.write_buffer(&self.instances, 0, bytemuck::cast_slice(&self.instance_data));
        }

        let mut encoder = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("frame") });
        {
            let sky = scene.sky.map(|c| f64::from(srgb_to_linear(c)));
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("boxes"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &self.color_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color { r: sky[0], g: sky[1], b: sky[2], a: 1.0 }),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.depth_view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.bind_group, &[]);
            pass.set_vertex_buffer(0, self.vertices.slice(..));
            pass.set_vertex_buffer(1, self.instances.slice(..));
            pass.set_index_buffer(self.indices.slice(..), wgpu::IndexFormat::Uint16);
            pass.draw_indexed(0..self.index_count, 0, 0..scene.blocks.len() as u32);
        }
        encoder.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &self.color,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &self.readback,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.padded_row),
                    rows_per_image: Some(HEIGHT),
                },
            },
            wgpu::Extent3d { width: WIDTH, height: HEIGHT, depth_or_array_layers: 1 },
        );
        self.queue.submit([encoder.finish()]);

        let slice = self.readback.slice(..);
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: Some(FRAME_TIMEOUT) })
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        match rx.recv_timeout(FRAME_TIMEOUT) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(RenderError::Readback(e.to_string())),
            Err(_) => return Err(RenderError::Readback(format!("no frame within {FRAME_TIMEOUT:?}"))),
        }
        {
            let mapped = slice.get_mapped_range().map_err(|e| RenderError::Readback(e.to_string()))?;
            let row = (WIDTH * 4) as usize;
            for (dst, src) in self.rgba.chunks_exact_mut(row).zip(mapped.chunks_exact(self.padded_row as usize)) {
                dst.copy_from_slice(&src[..row]);
            }
        }
        self.readback.unmap();
        Ok(&self.rgba)
    }
}

/// JPEG encoding into a reused buffer.
#[derive(Debug)]
pub struct JpegWriter {
    quality: u8,
    out: Vec<u8>,
}

impl Default for JpegWriter {
    fn default() -> JpegWriter {
        JpegWriter::new(JPEG_QUALITY)
    }
}

impl JpegWriter {
    /// An encoder at `quality` (1–100).
    pub fn new(quality: u8) -> JpegWriter {
        JpegWriter { quality: quality.clamp(1, 100), out: Vec::with_capacity(256 * 1024) }
    }

    /// Encodes a [`WIDTH`]×[`HEIGHT`] RGBA frame, after `prefix` (e.g. the image server's 12-byte
    /// header), and returns prefix + JPEG.
    pub fn encode(&mut self, prefix: &[u8], rgba: &[u8]) -> Result<&[u8], RenderError> {
        self.out.clear();
        self.out.extend_from_slice(prefix);
        stageact_jpeg::encode_rgba(&mut self.out, rgba, WIDTH as u16, HEIGHT as u16, self.quality)?;
        Ok(&self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cube_faces_wind_outward() {
        let (v, idx) = cube();
        for tri in idx.chunks_exact(3) {
            let p = |i: u16| Vec3::from_slice(&v[i as usize * VERTEX_FLOATS..][..3]);
            let n = Vec3::from_slice(&v[tri[0] as usize * VERTEX_FLOATS + 3..][..3]);
            let (a, b, c) = (p(tri[0]), p(tri[1]), p(tri[2]));
            assert!((b - a).cross(c - a).dot(n) > 0.0, "triangle {tri:?} winds inward");
        }
    }

    #[test]
    fn projection_centres_the_optical_axis_and_mirrors_nothing() {
        let scene = Scene { eye: Vec3::new(0.0, 0.0, 1.0), ..Scene::default() };
        let (u, v) = scene.project(Vec3::new(2.0, 0.0, 1.0)).expect("ahead is visible");
        assert!((u - WIDTH as f32 / 2.0).abs() < 0.5 && (v - HEIGHT as f32 / 2.0).abs() < 0.5, "{u} {v}");
        // +y is the camera's left, +z is up.
        let (u, _) = scene.project(Vec3::new(2.0, 0.5, 1.0)).expect("visible");
        assert!(u < WIDTH as f32 / 2.0);
        let (_, v) = scene.project(Vec3::new(2.0, 0.0, 1.5)).expect("visible");
        assert!(v < HEIGHT as f32 / 2.0);
        // The frame edge sits at half the field of view.
        let half_width = 2.0 * (HFOV / 2.0).tan();
        assert!(scene.project(Vec3::new(2.0, half_width * 0.99, 1.0)).is_some());
        assert!(scene.project(Vec3::new(2.0, half_width * 1.02, 1.0)).is_none());
        assert!(scene.project(Vec3::new(-2.0, 0.0, 1.0)).is_none(), "behind the camera");
    }
}
