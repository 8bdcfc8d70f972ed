// The project's BRDF (paper eqs. 2-5) in GLSL ES 3.0, term for term as polarface/shading/*.py and
// polarface/render.py: the two normalized Blinn-Phong lobes blended by alpha with the Cook-Torrance G and
// Schlick's F on n.w_i, the Ashikhmin-Shirley diffuse, the Fresnel-modulated ambient; value =
// exposure * light_rgb * (n.w_i)+ / d^2 * f, with f = s*f_d + f_a + f_s (parallel) or f_d + f_a (cross).
// Output: sRGB(clip(value, 0, 1)), as polarface render's PNG previews.

export const vertexShader = /* glsl */ `
in vec3 tangent3;
in float tsign;
out vec3 vPos;
out vec3 vNormal;
out vec3 vTangent;
out float vSign;
out vec2 vUv;
void main() {
  vPos = position;  // the mesh is in world units (scaled), modelMatrix is the identity
  vNormal = normal;
  vTangent = tangent3;
  vSign = tsign;
  vUv = uv;
  gl_Position = projectionMatrix * viewMatrix * vec4(position, 1.0);
}
`;

export const fragmentShader = /* glsl */ `
precision highp float;
uniform sampler2D albedoMap;
uniform sampler2D gainMap;
uniform sampler2D normalMap;
uniform sampler2D ambientMap;
uniform vec3 lightPos;
uniform vec3 lightRGB;
uniform vec3 diffuseScale;
uniform float alpha;
uniform float lambertBlend;  // β: f_d = (1 - β) eq. 4 + β kd / π (material.json diffuse_lambert_blend)
uniform float p1;
uniform float p2;
uniform float f0;
uniform float exposure;
uniform int lobesNormalized;
uniform int parallel;
uniform int useDiffuse;
uniform int useSpecular;
uniform int useAmbient;
uniform int useNormalMap;
uniform int bilinear;
in vec3 vPos;
in vec3 vNormal;
in vec3 vTangent;
in float vSign;
in vec2 vUv;
layout(location = 0) out highp vec4 fragColor;

const float PI = 3.141592653589793;

vec3 look(sampler2D t) { return bilinear == 1 ? textureLod(t, vUv, 0.0).rgb : texture(t, vUv).rgb; }
float pow5(float x) { float x2 = x * x; return x2 * x2 * x; }
float asFactor(float c) { return 1.0 - pow5(1.0 - 0.5 * c); }          // 1 - (1 - c/2)^5
float lobe(float nh, float p) {                                          // D_p
  float v = pow(max(nh, 0.0), p);
  return lobesNormalized == 1 ? v * (p + 2.0) / (2.0 * PI) : v;
}
vec3 toSrgb(vec3 x) {
  x = clamp(x, 0.0, 1.0);
  vec3 lo = x * 12.92;
  vec3 hi = 1.055 * pow(max(x, vec3(0.0031308)), vec3(1.0 / 2.4)) - 0.055;
  return mix(hi, lo, vec3(lessThanEqual(x, vec3(0.0031308))));
}

void main() {
  vec3 kd = look(albedoMap);
  vec3 ka = look(ambientMap);
  vec3 nts = look(normalMap);
  float ks = look(gainMap).r;
  // Shading normal (polarface/shading/normal_map.py): Gram-Schmidt tangent, b = sign (n x t), +Y = +v.
  vec3 n = normalize(vNormal);
  vec3 t = normalize(vTangent - dot(vTangent, n) * n);
  vec3 b = vSign * cross(n, t);
  vec3 m = useNormalMap == 1 ? normalize(nts) : vec3(0.0, 0.0, 1.0);
  vec3 ns = normalize(m.x * t + m.y * b + m.z * n);
  vec3 toLight = lightPos - vPos;
  float d = length(toLight);
  vec3 wi = toLight / max(d, 1e-20);
  vec3 wo = normalize(cameraPosition - vPos);
  vec3 h = normalize(wi + wo);
  float ci = dot(ns, wi), co = dot(ns, wo), nh = dot(ns, h), oh = dot(wo, h);
  vec3 value = vec3(0.0);
  if (ci > 0.0 && co > 0.0) {
    float cic = min(ci, 1.0), coc = min(co, 1.0);
    float a2 = asFactor(cic) * asFactor(coc);
    vec3 fd = kd * ((1.0 - lambertBlend) * (28.0 / (23.0 * PI)) * (1.0 - f0) * a2 + lambertBlend / PI);  // eq. 4
    vec3 fa = ka * (1.0 - (1.0 - f0) * a2);                              // eq. 5
    float D = alpha * lobe(nh, p1) + (1.0 - alpha) * lobe(nh, p2);
    float nhc = max(nh, 0.0), ohc = max(oh, 1e-6);
    float G = min(min(2.0 * nhc * coc / ohc, 2.0 * nhc * cic / ohc), 1.0);
    float F = f0 + (1.0 - f0) * pow5(1.0 - cic);                         // eq. 3
    float fs = ks * D * G * F / (4.0 * max(cic, 1e-6) * max(coc, 1e-6)); // eq. 2
    vec3 f = vec3(0.0);
    if (useDiffuse == 1) f += parallel == 1 ? fd * diffuseScale : fd;
    if (useAmbient == 1) f += fa;
    if (useSpecular == 1 && parallel == 1) f += vec3(fs);
    value = exposure * lightRGB * (ci / (d * d)) * f;
  }
  fragColor = vec4(toSrgb(value), 1.0);
}
`;
