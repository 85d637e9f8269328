// Shared by every program: the per-view uniform block and lighting/fog helpers.
// World frame: x east, y north, z up, metres; vertex positions and u_cam are relative to the scene's
// origin (near the map's centre, so float32 keeps millimetres), and the camera is subtracted before projection.
layout(std140) uniform Frame {
    mat4 u_vp;          // projection * view rotation (camera-relative positions)
    mat4 u_inv_vp;      // its inverse (sky rays)
    vec4 u_cam;         // camera position xyz, w = camera height above the road
    vec4 u_sun_dir;     // unit vector towards the sun, w = sun intensity
    vec4 u_sun_col;     // rgb
    vec4 u_ambient;     // rgb sky light
    vec4 u_fog;         // rgb fog colour, w = density per metre
    vec4 u_zenith;      // rgb sky at the zenith, w = cloud cover 0..1
    vec4 u_horizon;     // rgb sky at the horizon, w = sky haze 0..1
    vec4 u_params;      // x dusk 0/1, y exposure, z US markings 0/1, w lane width
    vec4 u_params2;     // xy cloud offset, z time seed, w unused
};

vec3 shade(vec3 base, vec3 n, float wrap) {
    float d = max((dot(n, u_sun_dir.xyz) + wrap) / (1.0 + wrap), 0.0);
    return base * (u_ambient.rgb + u_sun_col.rgb * u_sun_dir.w * d);
}

vec3 fogged(vec3 c, float dist) {
    float f = 1.0 - exp(-dist * u_fog.w);
    return mix(c, u_fog.rgb, clamp(f, 0.0, 1.0));
}

vec4 finish(vec3 c) {
    return vec4(clamp(c * u_params.y, 0.0, 1.0), 1.0);
}

// Box-filtered coverage of the interval [a, b] by a pixel of width fw centred at x.
float cover(float x, float a, float b, float fw) {
    return (clamp(x + 0.5 * fw, a, b) - clamp(x - 0.5 * fw, a, b)) / fw;
}
