// Forward shading: Blinn-Phong under one directional light with a PCF shadow map, ambient
// light, and procedural textures mapped from world x, y. Colours are linear; the colour target
// is sRGB, so the hardware encodes them.

struct Globals {
    view_proj: mat4x4<f32>,
    light_view_proj: mat4x4<f32>,
    camera_position: vec4<f32>,
    // xyz: unit direction towards the light; w: intensity.
    light_direction: vec4<f32>,
    // rgb: light colour; w: ambient intensity.
    light_color: vec4<f32>,
    // x: 1 with shadows, 0 without.
    options: vec4<f32>,
};

struct Object {
    model: mat4x4<f32>,
    // rgb: albedo; a: specular strength.
    color: vec4<f32>,
    // x: texture layer; y: texture repeats per metre; z: shininess.
    material: vec4<f32>,
};

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var shadow_map: texture_depth_2d;
@group(0) @binding(2) var shadow_sampler: sampler_comparison;
@group(0) @binding(3) var textures: texture_2d_array<f32>;
@group(0) @binding(4) var texture_sampler: sampler;
@group(1) @binding(0) var<uniform> object: Object;

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
};

@vertex
fn vs_main(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>) -> VertexOut {
    let world = object.model * vec4<f32>(position, 1.0);
    var out: VertexOut;
    out.clip = globals.view_proj * world;
    out.world = world.xyz;
    // Rigid transforms only: the model's rotation is its own normal matrix.
    out.normal = (object.model * vec4<f32>(normal, 0.0)).xyz;
    return out;
}

@vertex
fn vs_shadow(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>) -> @builtin(position) vec4<f32> {
    return globals.light_view_proj * object.model * vec4<f32>(position, 1.0);
}

@fragment
fn fs_main(in: VertexOut) -> @location(0) vec4<f32> {
    let n = normalize(in.normal);
    let l = globals.light_direction.xyz;
    let v = normalize(globals.camera_position.xyz - in.world);
    let h = normalize(l + v);
    let n_dot_l = max(dot(n, l), 0.0);

    let texel = textureSample(textures, texture_sampler, in.world.xy * object.material.y, i32(object.material.x)).r;
    let albedo = object.color.rgb * texel;

    // Offset along the normal against acne; outside the map counts as lit.
    let light_clip = globals.light_view_proj * vec4<f32>(in.world + n * 0.003, 1.0);
    let shadow_uv = vec2<f32>(light_clip.x * 0.5 + 0.5, 0.5 - light_clip.y * 0.5);
    let in_map = all(shadow_uv >= vec2<f32>(0.0)) && all(shadow_uv <= vec2<f32>(1.0)) && light_clip.z <= 1.0;
    let visibility = textureSampleCompareLevel(shadow_map, shadow_sampler, shadow_uv, light_clip.z - 0.0015);
    let lit = select(1.0, visibility, in_map && globals.options.x > 0.5);

    let intensity = globals.light_direction.w;
    let ambient = globals.light_color.w;
    let specular = object.color.a * pow(max(dot(n, h), 0.0), object.material.z) * select(0.0, 1.0, n_dot_l > 0.0);
    let light = globals.light_color.rgb * intensity * lit;
    let rgb = albedo * (ambient + light * n_dot_l) + light * specular;
    return vec4<f32>(min(rgb, vec3<f32>(1.0)), 1.0);
}
