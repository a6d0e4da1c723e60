//! The wgpu renderer: headless render-to-texture, shadow pass + lit pass, copy to buffers with
//! rows padded to 256 bytes, map, read. Pipelines, textures and buffers are created once and
//! reused; up to [`FRAMES_IN_FLIGHT`] views are queued before the oldest is read back.
//!
//! Depth uses a reversed, infinite-far projection into `Depth32Float`: the stored value is
//! `NEAR_M / z`, so metric z in the optical frame is `NEAR_M / d` exactly (0 = background).

use std::collections::VecDeque;
use std::num::NonZeroU64;

use bytemuck::{Pod, Zeroable};
use nalgebra::{Isometry3, Matrix4, Point3, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use super::mesh::Vertex;
use super::scene::RenderScene;
use super::texture::{self, TEXTURE_SIZE};
use super::{RenderError, RgbdImage};
use crate::scene::camera::{Camera, Intrinsics, look_at};

/// Views queued on the device before the oldest is read back.
pub const FRAMES_IN_FLIGHT: usize = 3;
/// Near plane of the camera projection.
pub const NEAR_M: f64 = 0.01;
const SHADOW_MAP_SIZE: u32 = 1024;
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Uniform slots are aligned to the largest offset alignment devices ask for.
const OBJECT_STRIDE: u64 = 256;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Globals {
    view_proj: [[f32; 4]; 4],
    light_view_proj: [[f32; 4]; 4],
    camera_position: [f32; 4],
    light_direction: [f32; 4],
    light_color: [f32; 4],
    options: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ObjectUniform {
    model: [[f32; 4]; 4],
    color: [f32; 4],
    material: [f32; 4],
}

fn columns(m: &Matrix4<f64>) -> [[f32; 4]; 4] {
    std::array::from_fn(|c| std::array::from_fn(|r| m[(r, c)] as f32))
}

/// World to clip for a pinhole camera: pixel centres land exactly on u = fx x/z + cx (OpenCV
/// convention, pixel i centred at u = i), reversed depth d = NEAR_M / z.
pub fn camera_view_proj(camera: &Camera) -> Matrix4<f64> {
    let Intrinsics {
        width,
        height,
        fx,
        fy,
        cx,
        cy,
    } = camera.intrinsics;
    let (w, h) = (f64::from(width), f64::from(height));
    #[rustfmt::skip]
    let projection = Matrix4::new(
        2.0 * fx / w, 0.0, (2.0 * cx + 1.0) / w - 1.0, 0.0,
        0.0, -2.0 * fy / h, 1.0 - (2.0 * cy + 1.0) / h, 0.0,
        0.0, 0.0, 0.0, NEAR_M,
        0.0, 0.0, 1.0, 0.0,
    );
    projection * camera.world_to_camera.to_homogeneous()
}

/// Orthographic light projection covering a sphere of `radius` around `center`.
fn light_view_proj(direction: &Vector3<f64>, center: &Point3<f64>, radius: f64) -> Matrix4<f64> {
    let d = direction.normalize();
    let eye = center - d * (2.0 * radius);
    let up = if d.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::y()
    };
    let view = look_at(&eye, center, &up);
    let far = 4.0 * radius;
    #[rustfmt::skip]
    let projection = Matrix4::new(
        1.0 / radius, 0.0, 0.0, 0.0,
        0.0, -1.0 / radius, 0.0, 0.0,
        0.0, 0.0, 1.0 / far, 0.0,
        0.0, 0.0, 0.0, 1.0,
    );
    projection * view.to_homogeneous()
}

/// One view to render: a camera looking at the scene's objects in the given poses.
pub struct View<'a> {
    pub camera: &'a Camera,
    /// World pose of every object of the loaded scene, in order.
    pub poses: &'a [Isometry3<f64>],
    pub shadows: bool,
    /// The previous view showed the same poses under the same light (another camera of the same
    /// frame): its shadow map is reused instead of drawn again.
    pub reuse_shadow_map: bool,
    /// Seed of this view's depth noise (used only when the scene enables noise).
    pub noise_seed: u64,
}

struct Targets {
    width: u32,
    height: u32,
    color_view: wgpu::TextureView,
    color: wgpu::Texture,
    depth_view: wgpu::TextureView,
    depth: wgpu::Texture,
}

struct Readback {
    color: wgpu::Buffer,
    depth: wgpu::Buffer,
    bytes_per_row: u32,
    width: u32,
    height: u32,
}

struct Loaded {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    /// (first index, index count) of each object.
    ranges: Vec<(u32, u32)>,
    objects: wgpu::Buffer,
    object_bind_group: wgpu::BindGroup,
    materials: Vec<([f32; 4], [f32; 4])>,
    casts_shadow: Vec<bool>,
}

/// A headless renderer on the best adapter wgpu finds.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter: wgpu::AdapterInfo,
    main_pipeline: wgpu::RenderPipeline,
    shadow_pipeline: wgpu::RenderPipeline,
    globals: wgpu::Buffer,
    main_bind_group: wgpu::BindGroup,
    shadow_bind_group: wgpu::BindGroup,
    shadow_view: wgpu::TextureView,
    object_layout: wgpu::BindGroupLayout,
    targets: Option<Targets>,
    readbacks: Vec<Readback>,
    loaded: Option<Loaded>,
}

fn uniform_entry(
    binding: u32,
    visibility: wgpu::ShaderStages,
    dynamic: bool,
    size: u64,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: dynamic,
            min_binding_size: NonZeroU64::new(size),
        },
        count: None,
    }
}

/// The Vulkan adapter (a GPU's driver, or lavapipe) and its device.
fn open_device() -> Result<(wgpu::AdapterInfo, wgpu::Device, wgpu::Queue), RenderError> {
    let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    descriptor.backends = wgpu::Backends::VULKAN;
    let instance = wgpu::Instance::new(descriptor);
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        ..Default::default()
    }))
    .map_err(|error| RenderError::NoAdapter(error.to_string()))?;
    let info = adapter.get_info();
    tracing::info!(
        "render adapter: {} ({:?}, {:?})",
        info.name,
        info.device_type,
        info.backend
    );
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("alignsim"),
        required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
        ..Default::default()
    }))
    .map_err(|error| RenderError::Device(error.to_string()))?;
    Ok((info, device, queue))
}

/// The main pass's globals: uniforms, the shadow map and its comparison sampler, the surface
/// textures and their sampler.
fn main_bind_group_layout(device: &wgpu::Device, globals_size: u64) -> wgpu::BindGroupLayout {
    let vertex_and_fragment = wgpu::ShaderStages::VERTEX | wgpu::ShaderStages::FRAGMENT;
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("main globals"),
        entries: &[
            uniform_entry(0, vertex_and_fragment, false, globals_size),
            wgpu::BindGroupLayoutEntry {
                binding: 1,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Depth,
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                count: None,
            },
            wgpu::BindGroupLayoutEntry {
                binding: 2,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Comparison),
                count: None,
            },
            wgpu::BindGroupLayoutEntry {
                binding: 3,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: true },
                    view_dimension: wgpu::TextureViewDimension::D2Array,
                    multisampled: false,
                },
                count: None,
            },
            wgpu::BindGroupLayoutEntry {
                binding: 4,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                count: None,
            },
        ],
    })
}

/// The lit main pipeline (reversed depth, back faces culled) and the shadow pipeline (both
/// faces cast, depth-biased), from `layouts` = [main, shadow, object].
fn pipelines(
    device: &wgpu::Device,
    shader: &wgpu::ShaderModule,
    [main_layout, shadow_layout, object_layout]: [&wgpu::BindGroupLayout; 3],
) -> (wgpu::RenderPipeline, wgpu::RenderPipeline) {
    let vertex_layout = Some(wgpu::VertexBufferLayout {
        array_stride: std::mem::size_of::<Vertex>() as u64,
        step_mode: wgpu::VertexStepMode::Vertex,
        attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3],
    });
    let main_pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("main"),
        bind_group_layouts: &[Some(main_layout), Some(object_layout)],
        immediate_size: 0,
    });
    let shadow_pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("shadow"),
        bind_group_layouts: &[Some(shadow_layout), Some(object_layout)],
        immediate_size: 0,
    });
    let primitive = wgpu::PrimitiveState {
        cull_mode: Some(wgpu::Face::Back),
        ..Default::default()
    };
    let main_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some("main"),
        layout: Some(&main_pipeline_layout),
        vertex: wgpu::VertexState {
            module: shader,
            entry_point: Some("vs_main"),
            compilation_options: Default::default(),
            buffers: std::slice::from_ref(&vertex_layout),
        },
        primitive,
        depth_stencil: Some(wgpu::DepthStencilState {
            format: DEPTH_FORMAT,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Greater),
            stencil: Default::default(),
            bias: Default::default(),
        }),
        multisample: Default::default(),
        fragment: Some(wgpu::FragmentState {
            module: shader,
            entry_point: Some("fs_main"),
            compilation_options: Default::default(),
            targets: &[Some(COLOR_FORMAT.into())],
        }),
        multiview_mask: None,
        cache: None,
    });
    let shadow_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some("shadow"),
        layout: Some(&shadow_pipeline_layout),
        vertex: wgpu::VertexState {
            module: shader,
            entry_point: Some("vs_shadow"),
            compilation_options: Default::default(),
            buffers: std::slice::from_ref(&vertex_layout),
        },
        // Both faces cast: the floor plane and thin parts are single-sided.
        primitive: wgpu::PrimitiveState::default(),
        depth_stencil: Some(wgpu::DepthStencilState {
            format: DEPTH_FORMAT,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::LessEqual),
            stencil: Default::default(),
            bias: wgpu::DepthBiasState {
                constant: 2,
                slope_scale: 2.0,
                clamp: 0.0,
            },
        }),
        multisample: Default::default(),
        fragment: None,
        multiview_mask: None,
        cache: None,
    });
    (main_pipeline, shadow_pipeline)
}

impl Renderer {
    /// Finds an adapter (Vulkan: a GPU, or Mesa's lavapipe on CPU-only machines) and builds the
    /// pipelines.
    pub fn new() -> Result<Renderer, RenderError> {
        let (info, device, queue) = open_device()?;

        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("shader.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let globals_size = std::mem::size_of::<Globals>() as u64;
        let object_size = std::mem::size_of::<ObjectUniform>() as u64;
        let vertex_and_fragment = wgpu::ShaderStages::VERTEX | wgpu::ShaderStages::FRAGMENT;
        let main_layout = main_bind_group_layout(&device, globals_size);
        let shadow_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("shadow globals"),
            entries: &[uniform_entry(
                0,
                wgpu::ShaderStages::VERTEX,
                false,
                globals_size,
            )],
        });
        let object_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("object"),
            entries: &[uniform_entry(0, vertex_and_fragment, true, object_size)],
        });
        let (main_pipeline, shadow_pipeline) = pipelines(
            &device,
            &shader,
            [&main_layout, &shadow_layout, &object_layout],
        );

        let globals = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("globals"),
            size: globals_size,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let shadow_texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("shadow map"),
            size: wgpu::Extent3d {
                width: SHADOW_MAP_SIZE,
                height: SHADOW_MAP_SIZE,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        });
        let shadow_view = shadow_texture.create_view(&Default::default());
        let layers = crate::scene::TextureKind::ALL.len() as u32;
        let surface_textures = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("surface textures"),
            size: wgpu::Extent3d {
                width: TEXTURE_SIZE,
                height: TEXTURE_SIZE,
                depth_or_array_layers: layers,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba8Unorm,
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &surface_textures,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            &texture::texture_array_texels(),
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(4 * TEXTURE_SIZE),
                rows_per_image: Some(TEXTURE_SIZE),
            },
            wgpu::Extent3d {
                width: TEXTURE_SIZE,
                height: TEXTURE_SIZE,
                depth_or_array_layers: layers,
            },
        );
        let surface_view = surface_textures.create_view(&wgpu::TextureViewDescriptor {
            dimension: Some(wgpu::TextureViewDimension::D2Array),
            ..Default::default()
        });
        let shadow_sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("shadow"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            compare: Some(wgpu::CompareFunction::LessEqual),
            ..Default::default()
        });
        let texture_sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("surface"),
            address_mode_u: wgpu::AddressMode::Repeat,
            address_mode_v: wgpu::AddressMode::Repeat,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let main_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("main globals"),
            layout: &main_layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: globals.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(&shadow_view),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::Sampler(&shadow_sampler),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: wgpu::BindingResource::TextureView(&surface_view),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: wgpu::BindingResource::Sampler(&texture_sampler),
                },
            ],
        });
        let shadow_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("shadow globals"),
            layout: &shadow_layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: globals.as_entire_binding(),
            }],
        });
        Ok(Renderer {
            device,
            queue,
            adapter: info,
            main_pipeline,
            shadow_pipeline,
            globals,
            main_bind_group,
            shadow_bind_group,
            shadow_view,
            object_layout,
            targets: None,
            readbacks: Vec::new(),
            loaded: None,
        })
    }

    /// "name (device type, backend)" of the adapter in use.
    pub fn adapter_summary(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.adapter.name, self.adapter.device_type, self.adapter.backend
        )
    }

    /// Uploads a scene's meshes and materials; views then pose its objects.
    pub fn load(&mut self, scene: &RenderScene) {
        let mut vertices: Vec<Vertex> = Vec::new();
        let mut indices: Vec<u32> = Vec::new();
        let mut ranges = Vec::new();
        for object in &scene.objects {
            let base = vertices.len() as u32;
            ranges.push((indices.len() as u32, object.mesh.indices.len() as u32));
            vertices.extend_from_slice(&object.mesh.vertices);
            indices.extend(object.mesh.indices.iter().map(|i| i + base));
        }
        let create = |label: &str, contents: &[u8], usage: wgpu::BufferUsages| {
            let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: (contents.len() as u64)
                    .max(16)
                    .next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT),
                usage: usage | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.queue.write_buffer(&buffer, 0, contents);
            buffer
        };
        let vertices = create(
            "vertices",
            bytemuck::cast_slice(&vertices),
            wgpu::BufferUsages::VERTEX,
        );
        let indices = create(
            "indices",
            bytemuck::cast_slice(&indices),
            wgpu::BufferUsages::INDEX,
        );
        let objects = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("objects"),
            size: OBJECT_STRIDE * scene.objects.len().max(1) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let object_bind_group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("object"),
            layout: &self.object_layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &objects,
                    offset: 0,
                    size: NonZeroU64::new(std::mem::size_of::<ObjectUniform>() as u64),
                }),
            }],
        });
        let materials = scene
            .objects
            .iter()
            .map(|object| {
                let m = &object.material;
                (
                    [
                        m.color[0] as f32,
                        m.color[1] as f32,
                        m.color[2] as f32,
                        m.specular as f32,
                    ],
                    [
                        texture::layer(m.texture) as f32,
                        m.texture_scale_per_m as f32,
                        m.shininess as f32,
                        0.0,
                    ],
                )
            })
            .collect();
        self.loaded = Some(Loaded {
            vertices,
            indices,
            ranges,
            objects,
            object_bind_group,
            materials,
            casts_shadow: scene.objects.iter().map(|o| o.casts_shadow).collect(),
        });
    }

    fn ensure_targets(&mut self, width: u32, height: u32) {
        if self
            .targets
            .as_ref()
            .is_some_and(|t| t.width == width && t.height == height)
        {
            return;
        }
        let size = wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        };
        let texture = |label: &str, format: wgpu::TextureFormat| {
            self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            })
        };
        let color = texture("color", COLOR_FORMAT);
        let depth = texture("depth", DEPTH_FORMAT);
        self.targets = Some(Targets {
            width,
            height,
            color_view: color.create_view(&Default::default()),
            color,
            depth_view: depth.create_view(&Default::default()),
            depth,
        });
        let bytes_per_row = (4 * width).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
        self.readbacks = (0..FRAMES_IN_FLIGHT)
            .map(|_| {
                let buffer = |label: &str| {
                    self.device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some(label),
                        size: u64::from(bytes_per_row) * u64::from(height),
                        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                        mapped_at_creation: false,
                    })
                };
                Readback {
                    color: buffer("color readback"),
                    depth: buffer("depth readback"),
                    bytes_per_row,
                    width,
                    height,
                }
            })
            .collect();
    }

    /// Records and submits one view into readback slot `slot`.
    fn submit(
        &mut self,
        scene: &RenderScene,
        view: &View<'_>,
        slot: usize,
    ) -> Result<wgpu::SubmissionIndex, RenderError> {
        let loaded = self.loaded.as_ref().ok_or(RenderError::NotLoaded)?;
        if view.poses.len() != loaded.ranges.len() {
            return Err(RenderError::PoseCount {
                expected: loaded.ranges.len(),
                got: view.poses.len(),
            });
        }
        let lighting = &scene.lighting;
        let towards_light = -lighting.direction.normalize();
        let center = view.camera.center();
        let globals = Globals {
            view_proj: columns(&camera_view_proj(view.camera)),
            light_view_proj: columns(&light_view_proj(
                &lighting.direction,
                &scene.shadow_center_m,
                scene.shadow_radius_m,
            )),
            camera_position: [center.x as f32, center.y as f32, center.z as f32, 1.0],
            light_direction: [
                towards_light.x as f32,
                towards_light.y as f32,
                towards_light.z as f32,
                lighting.intensity as f32,
            ],
            light_color: [
                lighting.color[0] as f32,
                lighting.color[1] as f32,
                lighting.color[2] as f32,
                lighting.ambient as f32,
            ],
            options: [if view.shadows { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0],
        };
        self.queue
            .write_buffer(&self.globals, 0, bytemuck::bytes_of(&globals));
        let mut object_bytes = vec![0u8; OBJECT_STRIDE as usize * loaded.ranges.len()];
        for (i, (pose, (color, material))) in view.poses.iter().zip(&loaded.materials).enumerate() {
            let uniform = ObjectUniform {
                model: columns(&pose.to_homogeneous()),
                color: *color,
                material: *material,
            };
            let start = i * OBJECT_STRIDE as usize;
            object_bytes[start..start + std::mem::size_of::<ObjectUniform>()]
                .copy_from_slice(bytemuck::bytes_of(&uniform));
        }
        self.queue.write_buffer(&loaded.objects, 0, &object_bytes);

        let targets = self
            .targets
            .as_ref()
            .expect("targets exist after ensure_targets");
        let mut encoder = self.device.create_command_encoder(&Default::default());
        let draw_all = |pass: &mut wgpu::RenderPass<'_>, shadow_pass: bool| {
            pass.set_vertex_buffer(0, loaded.vertices.slice(..));
            pass.set_index_buffer(loaded.indices.slice(..), wgpu::IndexFormat::Uint32);
            // Front to back: scenes list background first, and early depth rejection then
            // skips shading most hidden fragments.
            for (i, &(first, count)) in loaded.ranges.iter().enumerate().rev() {
                if shadow_pass && !loaded.casts_shadow[i] {
                    continue;
                }
                pass.set_bind_group(
                    1,
                    &loaded.object_bind_group,
                    &[(i as u64 * OBJECT_STRIDE) as u32],
                );
                pass.draw_indexed(first..first + count, 0, 0..1);
            }
        };
        if view.shadows && !view.reuse_shadow_map {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("shadow"),
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.shadow_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Store,
                    }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            pass.set_pipeline(&self.shadow_pipeline);
            pass.set_bind_group(0, &self.shadow_bind_group, &[]);
            draw_all(&mut pass, true);
        }
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("main"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &targets.color_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &targets.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(0.0),
                        store: wgpu::StoreOp::Store,
                    }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            pass.set_pipeline(&self.main_pipeline);
            pass.set_bind_group(0, &self.main_bind_group, &[]);
            draw_all(&mut pass, false);
        }
        let readback = &self.readbacks[slot];
        for (texture, buffer, aspect) in [
            (&targets.color, &readback.color, wgpu::TextureAspect::All),
            (
                &targets.depth,
                &readback.depth,
                wgpu::TextureAspect::DepthOnly,
            ),
        ] {
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(readback.bytes_per_row),
                        rows_per_image: Some(targets.height),
                    },
                },
                wgpu::Extent3d {
                    width: targets.width,
                    height: targets.height,
                    depth_or_array_layers: 1,
                },
            );
        }
        let index = self.queue.submit([encoder.finish()]);
        for buffer in [&readback.color, &readback.depth] {
            buffer.slice(..).map_async(wgpu::MapMode::Read, |_| {});
        }
        Ok(index)
    }

    /// Waits for slot `slot` and converts it to an image.
    fn read(
        &self,
        slot: usize,
        index: wgpu::SubmissionIndex,
        noise: Option<(f64, u64)>,
    ) -> Result<RgbdImage, RenderError> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            })
            .map_err(|error| RenderError::Device(error.to_string()))?;
        let readback = &self.readbacks[slot];
        let (width, height) = (readback.width as usize, readback.height as usize);
        let row = readback.bytes_per_row as usize;
        let mut color_rgb = Vec::with_capacity(width * height * 3);
        let mut depth_m = Vec::with_capacity(width * height);
        {
            let mapped = |buffer: &wgpu::Buffer| {
                buffer
                    .slice(..)
                    .get_mapped_range()
                    .map_err(|error| RenderError::Device(error.to_string()))
            };
            let color = mapped(&readback.color)?;
            let depth = mapped(&readback.depth)?;
            for y in 0..height {
                for pixel in color[y * row..y * row + 4 * width].chunks_exact(4) {
                    color_rgb.extend_from_slice(&pixel[..3]);
                }
                let depth_row: &[f32] = bytemuck::cast_slice(&depth[y * row..y * row + 4 * width]);
                depth_m.extend(depth_row.iter().map(|&d| {
                    if d > 0.0 {
                        (NEAR_M / f64::from(d)) as f32
                    } else {
                        0.0
                    }
                }));
            }
        }
        readback.color.unmap();
        readback.depth.unmap();
        if let Some((sigma_at_1m, seed)) = noise {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            for z in depth_m.iter_mut().filter(|z| **z > 0.0) {
                let gaussian: f64 = StandardNormal.sample(&mut rng);
                *z = (f64::from(*z) + sigma_at_1m * f64::from(*z).powi(2) * gaussian).max(0.0)
                    as f32;
            }
        }
        Ok(RgbdImage {
            width: readback.width,
            height: readback.height,
            color_rgb,
            depth_m,
        })
    }

    /// Renders views in order, keeping up to [`FRAMES_IN_FLIGHT`] queued, and hands each image
    /// to `sink` with its index as soon as it is read back.
    pub fn render_each<E: From<RenderError>>(
        &mut self,
        scene: &RenderScene,
        views: &[View<'_>],
        mut sink: impl FnMut(usize, RgbdImage) -> Result<(), E>,
    ) -> Result<(), E> {
        let noise = |view: &View<'_>| {
            (scene.depth_noise_at_1m_m > 0.0)
                .then_some((scene.depth_noise_at_1m_m, view.noise_seed))
        };
        // What the depth camera makes of the rendered z.
        let sensed = |view: &View<'_>, mut image: RgbdImage| {
            crate::synth::sensor::apply(
                &scene.depth_model,
                &mut image,
                &view.camera.intrinsics,
                view.noise_seed,
            );
            image
        };
        let mut pending: VecDeque<(usize, usize, wgpu::SubmissionIndex)> = VecDeque::new();
        for (i, view) in views.iter().enumerate() {
            let size = (view.camera.intrinsics.width, view.camera.intrinsics.height);
            let resized = self
                .targets
                .as_ref()
                .is_none_or(|t| (t.width, t.height) != size);
            if resized || pending.len() == FRAMES_IN_FLIGHT {
                // A resize replaces the readback buffers: drain everything first.
                let drain = if resized { pending.len() } else { 1 };
                for _ in 0..drain {
                    let (index, slot, submission) = pending.pop_front().expect("pending view");
                    let image = self.read(slot, submission, noise(&views[index]))?;
                    sink(index, sensed(&views[index], image))?;
                }
            }
            self.ensure_targets(size.0, size.1);
            let slot = i % FRAMES_IN_FLIGHT;
            let submission = self.submit(scene, view, slot)?;
            pending.push_back((i, slot, submission));
        }
        while let Some((index, slot, submission)) = pending.pop_front() {
            let image = self.read(slot, submission, noise(&views[index]))?;
            sink(index, sensed(&views[index], image))?;
        }
        Ok(())
    }

    /// Renders views and returns all images (for a handful of views; use
    /// [`Renderer::render_each`] for long sequences).
    pub fn render(
        &mut self,
        scene: &RenderScene,
        views: &[View<'_>],
    ) -> Result<Vec<RgbdImage>, RenderError> {
        let mut images = Vec::with_capacity(views.len());
        self.render_each(scene, views, |_, image| {
            images.push(image);
            Ok::<(), RenderError>(())
        })?;
        Ok(images)
    }
}
