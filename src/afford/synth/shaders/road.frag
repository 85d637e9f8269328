// Road surface with procedural markings in the edge's (u, v) frame (see afford/synth/layout.py):
// u along the edge from its start node, v metres right of the node order.
// a1 = (edge length L, junction trim at u=0, trim at u=L, half carriageway width)
// a2 = (v of backward lanes' inner edge, v of forward lanes' inner edge, backward lanes, forward lanes)
// a3 = (bike lane width left, right, flags, paint wear)
uniform sampler2D u_noise;
uniform sampler2D u_bike;
in vec2 v_uv;
in vec2 v_world;
flat in vec4 v_a1;
flat in vec4 v_a2;
flat in vec4 v_a3;
out vec4 f_color;

const float LINE = 0.14;      // line width, metres
const float STOP = 0.45;      // stop line width
const float ZEBRA = 3.0;      // crosswalk depth
const float STENCIL_P = 15.0; // a bike stencil every this many metres

float dashed(float u, float period, float dash, float fwu) {
    float c = cover(mod(u, period), 0.0, dash, fwu);
    return mix(c, dash / period, smoothstep(0.3 * period, period, fwu));
}

void main() {
    vec4 nz = texture(u_noise, v_world * 0.23);
    vec4 nz2 = texture(u_noise, v_world * 0.021);
    float grain = 0.86 + 0.2 * nz.r + 0.12 * (nz2.g - 0.5);
    vec3 asphalt = vec3(0.30, 0.30, 0.31) * grain;
    int flags = int(v_a3.z + 0.5);
    vec3 col = asphalt;
    if ((flags & 16) == 0) {
        float u = v_uv.x, v = v_uv.y;
        float L = v_a1.x, t0 = v_a1.y, t1 = v_a1.z, hw = v_a1.w;
        float vb = v_a2.x, vf = v_a2.y, nb = v_a2.z, nf = v_a2.w;
        float bl = v_a3.x, br = v_a3.y;
        float lw = u_params.w;
        bool us = u_params.z > 0.5 && u_params.z < 1.5;
        bool fi = u_params.z > 1.5;  // Finland: EU lines, but the centre line between directions is yellow
        bool cross0 = (flags & 1) != 0, cross1 = (flags & 2) != 0;
        float fwv = max(fwidth(v), 1e-4), fwu = max(fwidth(u), 1e-4);
        float rf = vf + nf * lw, rb = vb - nb * lw;  // kerb-side edges of the lane blocks
        // Markings stop at the stop line of a junction end.
        float g0 = t0 > 0.0 ? t0 + (cross0 ? ZEBRA + 0.6 : 0.4) : 0.0;
        float g1 = t1 > 0.0 ? t1 + (cross1 ? ZEBRA + 0.6 : 0.4) : 0.0;
        float inside = cover(u, g0 + STOP, L - g1 - STOP, fwu);
        float white = 0.0, yellow = 0.0;
        float h = 0.5 * LINE;

        // bike lanes: tinted surface, stencils
        float bikeR = br > 0.0 ? cover(v, hw, hw + br, fwv) : 0.0;
        float bikeL = bl > 0.0 ? cover(v, -hw - bl, -hw, fwv) : 0.0;
        vec3 tint = us ? vec3(0.22, 0.50, 0.30) : vec3(0.58, 0.26, 0.22);
        col = mix(col, tint * grain, 0.85 * (bikeR + bikeL) * inside);
        float su = mod(u, STENCIL_P) - 8.0;
        if (su > 0.0 && su < 1.8 && inside > 0.5) {
            if (br > 0.0 && v > hw && v < hw + br)
                white += texture(u_bike, vec2((v - hw) / br, 1.0 - su / 1.8)).r;
            if (bl > 0.0 && v < -hw && v > -hw - bl)
                white += texture(u_bike, vec2((-hw - v) / bl, su / 1.8)).r;
        }
        if (br > 0.0 && (flags & 8) != 0) white += cover(v, hw + br - h, hw + br + h, fwv) * dashed(u, 2.0, 1.0, fwu) * inside;
        if (bl > 0.0 && (flags & 4) != 0) white += cover(v, -hw - bl - h, -hw - bl + h, fwv) * dashed(u, 2.0, 1.0, fwu) * inside;

        // edge lines on the kerb side of each travel direction, left edge of one-way roads
        if (nf > 0.5) white += cover(v, rf - h, rf + h, fwv) * inside;
        if (nb > 0.5) white += cover(v, rb - h, rb + h, fwv) * inside;
        float left1 = 0.0;
        if (nf > 0.5 && nb < 0.5) left1 = cover(v, vf, vf + LINE, fwv) * inside;
        if (nb > 0.5 && nf < 0.5) left1 = cover(v, vb - LINE, vb, fwv) * inside;
        if (us) yellow += left1; else white += left1;

        // centre line(s) of two-way roads
        if (nf > 0.5 && nb > 0.5) {
            if (abs(vf - vb) < 0.01) {
                if (us) {
                    yellow += (cover(v, vb - 0.1 - LINE, vb - 0.1, fwv) + cover(v, vb + 0.1, vb + 0.1 + LINE, fwv)) * inside;
                } else {
                    float c1 = cover(v, vb - h, vb + h, fwv) * (nf + nb < 2.5 ? dashed(u, 6.0, 3.0, fwu) : 1.0) * inside;
                    if (fi) yellow += c1; else white += c1;
                }
            } else {
                float c2 = (cover(v, vb, vb + LINE, fwv) + cover(v, vf - LINE, vf, fwv)) * inside;
                if (us || fi) yellow += c2; else white += c2;
            }
        }
        // dashed dividers between lanes of one direction
        for (int k = 1; k < 8; k++) {
            float fk = float(k);
            if (fk < nf) white += cover(v, vf + fk * lw - h, vf + fk * lw + h, fwv) * dashed(u, us ? 12.0 : 9.0, 3.0, fwu) * inside;
            if (fk < nb) white += cover(v, vb - fk * lw - h, vb - fk * lw + h, fwv) * dashed(u + 4.5, us ? 12.0 : 9.0, 3.0, fwu) * inside;
        }
        // crosswalks and stop lines at junction ends
        float across = cover(v, -hw - bl, hw + br, fwv);
        float zebra = cover(mod(v + 64.25, 1.0), 0.0, 0.5, fwv);
        zebra = mix(zebra, 0.5, smoothstep(0.3, 1.0, fwv));
        if (cross0) white += cover(u, t0, t0 + ZEBRA, fwu) * zebra * across;
        if (cross1) white += cover(u, L - t1 - ZEBRA, L - t1, fwu) * zebra * across;
        if (t0 > 0.0 && nb > 0.5) white += cover(u, g0, g0 + STOP, fwu) * cover(v, rb, vb, fwv);
        if (t1 > 0.0 && nf > 0.5) white += cover(u, L - g1 - STOP, L - g1, fwu) * cover(v, vf, rf, fwv);

        float wear = v_a3.w * (0.5 + nz.g);
        float paint = clamp(1.0 - wear, 0.25, 1.0);
        col = mix(col, vec3(0.86, 0.86, 0.84), clamp(white, 0.0, 1.0) * paint);
        col = mix(col, vec3(0.92, 0.72, 0.16), clamp(yellow, 0.0, 1.0) * paint);
    }
    vec3 c = shade(col, vec3(0.0, 0.0, 1.0), 0.0);
    float dist = length(vec3(v_world, 0.0) - u_cam.xyz);
    f_color = finish(fogged(c, dist));
}
