"""GLSL 3.30 programs of the town renderer: a procedural sky and the lit, textured scene.

Mesh kinds (second vertex flag): 0 plain, 1 foliage (season tint), 2 ground, grass and roofs
(snow on upward faces), 3 window glass (lit at night when its first flag < u_window_lit),
4 lamp head (glows when lamps are on), 5 road (half the snow: tyre tracks).
"""

SKY_VERTEX = """
#version 330
in vec2 in_pos;
void main() { gl_Position = vec4(in_pos, 0.999, 1.0); }
"""

SKY_FRAGMENT = """
#version 330
uniform mat3 u_R;
uniform vec3 u_t;
uniform mat3 u_K_inv;
uniform vec2 u_size;
uniform vec3 u_sky_top;
uniform vec3 u_sky_horizon;
uniform float u_exposure;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
void main() {
    // gl_FragCoord is the pixel centre (u + 0.5, v + 0.5); framebuffer row v is image row v.
    vec3 ray = transpose(u_R) * (u_K_inv * vec3(gl_FragCoord.xy - 0.5, 1.0));
    float elevation = clamp(normalize(ray).z, 0.0, 1.0);
    vec3 sky = mix(u_sky_horizon, u_sky_top, pow(elevation, 0.6));
    f_color = vec4(clamp(sky * u_exposure, 0.0, 1.0), 1.0);
    f_depth = 0.0;
}
"""

SCENE_VERTEX = """
#version 330
uniform mat3 u_R;
uniform vec3 u_t;
uniform mat4 u_projection;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_tint;
in vec2 in_flags;
out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_tint;
out vec2 v_flags;
out float v_z;
void main() {
    vec3 cam = u_R * in_pos + u_t;
    gl_Position = u_projection * vec4(cam, 1.0);
    v_world = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
    v_tint = in_tint;
    v_flags = in_flags;
    v_z = cam.z;
}
"""

SCENE_FRAGMENT = """
#version 330
#define MAX_LAMPS 16
uniform sampler2D u_texture;
uniform float u_lod_bias;
uniform mat3 u_R;
uniform vec3 u_t;
uniform vec3 u_ambient;
uniform vec3 u_sun_dir;
uniform vec3 u_sun_color;
uniform vec3 u_lamp_pos[MAX_LAMPS];
uniform int u_lamp_count;
uniform vec3 u_lamp_color;
uniform float u_lamp_glow;
uniform float u_window_lit;
uniform float u_window_glow;
uniform vec3 u_foliage_tint;
uniform float u_foliage_mix;
uniform float u_snow;
uniform vec3 u_fog_color;
uniform float u_fog;
uniform float u_exposure;
in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
in vec3 v_tint;
in vec2 v_flags;
in float v_z;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;

void main() {
    // A negative LOD bias keeps detail that isotropic mipmapping blurs away at grazing angles.
    vec4 texel = texture(u_texture, v_uv, u_lod_bias);
    if (texel.a < 0.5) discard;
    int kind = int(v_flags.y + 0.5);
    vec3 albedo = texel.rgb * v_tint;
    float luma = dot(texel.rgb, vec3(0.299, 0.587, 0.114));
    vec3 eye = transpose(u_R) * -u_t;
    vec3 n = normalize(v_normal);
    if (dot(n, eye - v_world) < 0.0) n = -n;
    if (kind == 1) albedo = mix(albedo, luma * u_foliage_tint * 2.0, u_foliage_mix);
    if ((kind == 2 || kind == 1 || kind == 5) && n.z > 0.5) {
        float cover = kind == 5 ? 0.5 * u_snow : u_snow;
        albedo = mix(albedo, vec3(0.9, 0.92, 0.96) * (0.8 + 0.25 * luma), cover);
    }
    vec3 light = u_ambient * (0.75 + 0.25 * n.z) + u_sun_color * max(dot(n, u_sun_dir), 0.0);
    for (int i = 0; i < u_lamp_count; ++i) {
        vec3 to_lamp = u_lamp_pos[i] - v_world;
        float falloff = 1.0 / (1.0 + dot(to_lamp, to_lamp) / 25.0);
        light += u_lamp_color * falloff * (0.3 + 0.7 * max(dot(n, normalize(to_lamp)), 0.0));
    }
    vec3 color = albedo * light;
    if (kind == 3 && v_flags.x < u_window_lit) color += u_window_glow * vec3(1.0, 0.82, 0.55) * (0.35 + 0.65 * luma);
    if (kind == 4) color += u_lamp_glow * vec3(1.0, 0.9, 0.7);
    color = mix(u_fog_color, color, exp(-u_fog * length(eye - v_world)));
    f_color = vec4(clamp(color * u_exposure, 0.0, 1.0), 1.0);
    f_depth = v_z;
}
"""
