/* First-hit ray casting with Embree 4, called directly (see stages/common/render.py).
 *
 * The same scene and the same queries as embreex (the Python binding the renderer used alone
 * before, and still uses where this cannot be built): a new device per scene, scene flag
 * ROBUST, one triangle geometry with float3 vertices (16-byte stride) and uint3 indices, and per
 * ray rtcIntersect1 with tnear = 0, tfar = 1e37, mask = all, time = 0, flags = 0. What differs is
 * only the copy of the mesh into Embree's buffers: a memcpy-like loop here, a Python-level loop
 * over every vertex and triangle in embreex (~0.25 s for a 150k-vertex mesh, most of the cost of
 * a renderer).
 *
 * Embree's API is declared here, for the parts used (embree4/rtcore*.h, Apache-2.0; the values
 * of the enums and the layout of RTCRayHit are those of Embree 4). The hit record is followed by
 * spare room, so a build with more instance levels writes into padding, not past the struct.
 */
#include <stdint.h>
#include <stdlib.h>

typedef struct RTCDeviceTy *RTCDevice;
typedef struct RTCSceneTy *RTCScene;
typedef struct RTCGeometryTy *RTCGeometry;

enum { RTC_GEOMETRY_TYPE_TRIANGLE = 0 };
enum { RTC_BUFFER_TYPE_INDEX = 0, RTC_BUFFER_TYPE_VERTEX = 1 };
enum { RTC_FORMAT_UINT3 = 0x5003, RTC_FORMAT_FLOAT3 = 0x9003 };
enum { RTC_SCENE_FLAG_ROBUST = (1 << 2) };
#define RTC_INVALID_GEOMETRY_ID 0xFFFFFFFFu

struct __attribute__((aligned(16))) RTCRay {
    float org_x, org_y, org_z, tnear;
    float dir_x, dir_y, dir_z, time;
    float tfar;
    unsigned int mask, id, flags;
};
struct __attribute__((aligned(16))) RTCHit {
    float Ng_x, Ng_y, Ng_z, u, v;
    unsigned int primID, geomID;
    unsigned int instID[1];
    unsigned int spare[15];
};
struct RTCRayHit {
    struct RTCRay ray;
    struct RTCHit hit;
};

RTCDevice rtcNewDevice(const char *config);
void rtcReleaseDevice(RTCDevice device);
RTCScene rtcNewScene(RTCDevice device);
void rtcSetSceneFlags(RTCScene scene, int flags);
void rtcCommitScene(RTCScene scene);
void rtcReleaseScene(RTCScene scene);
RTCGeometry rtcNewGeometry(RTCDevice device, int type);
void *rtcSetNewGeometryBuffer(RTCGeometry geometry, int type, unsigned int slot, int format, size_t byteStride,
                              size_t itemCount);
void rtcCommitGeometry(RTCGeometry geometry);
unsigned int rtcAttachGeometry(RTCScene scene, RTCGeometry geometry);
void rtcReleaseGeometry(RTCGeometry geometry);
void rtcIntersect1(RTCScene scene, struct RTCRayHit *rayhit, void *args);

typedef struct {
    RTCDevice device;
    RTCScene scene;
} scene_t;

/* nv float32 vertices V (nv, 3), nf triangles F (nf, 3) int32 -> a committed scene, or NULL */
void *es_new(int64_t nv, const float *V, int64_t nf, const int32_t *F) {
    scene_t *s = (scene_t *)calloc(1, sizeof(scene_t));
    if (!s) return NULL;
    s->device = rtcNewDevice(NULL);
    if (!s->device) { free(s); return NULL; }
    s->scene = rtcNewScene(s->device);
    rtcSetSceneFlags(s->scene, RTC_SCENE_FLAG_ROBUST);
    RTCGeometry g = rtcNewGeometry(s->device, RTC_GEOMETRY_TYPE_TRIANGLE);
    float *vb = (float *)rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 4 * sizeof(float),
                                                 (size_t)nv);
    unsigned int *ib = (unsigned int *)rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                                               3 * sizeof(unsigned int), (size_t)nf);
    if (!vb || !ib) {
        rtcReleaseGeometry(g);
        rtcReleaseScene(s->scene);
        rtcReleaseDevice(s->device);
        free(s);
        return NULL;
    }
    for (int64_t i = 0; i < nv; i++) {
        vb[4 * i] = V[3 * i];
        vb[4 * i + 1] = V[3 * i + 1];
        vb[4 * i + 2] = V[3 * i + 2];
        vb[4 * i + 3] = 0.0f;
    }
    for (int64_t i = 0; i < 3 * nf; i++) ib[i] = (unsigned int)F[i];
    rtcCommitGeometry(g);
    rtcAttachGeometry(s->scene, g);
    rtcReleaseGeometry(g);
    rtcCommitScene(s->scene);
    return s;
}

void es_free(void *handle) {
    scene_t *s = (scene_t *)handle;
    if (!s) return;
    rtcReleaseScene(s->scene);
    rtcReleaseDevice(s->device);
    free(s);
}

/* n rays (org, dir: (n, 3) float32) -> prim (n,) int32 (-1: no hit), u, v, tfar (n,) float32 */
void es_cast(void *handle, int64_t n, const float *org, const float *dir, int32_t *prim, float *u, float *v,
             float *tfar) {
    scene_t *s = (scene_t *)handle;
    struct RTCRayHit rh;
    for (int64_t i = 0; i < n; i++) {
        rh.ray.org_x = org[3 * i];
        rh.ray.org_y = org[3 * i + 1];
        rh.ray.org_z = org[3 * i + 2];
        rh.ray.dir_x = dir[3 * i];
        rh.ray.dir_y = dir[3 * i + 1];
        rh.ray.dir_z = dir[3 * i + 2];
        rh.ray.tnear = 0.0f;
        rh.ray.tfar = 1e37f;
        rh.ray.mask = 0xFFFFFFFFu;
        rh.ray.time = 0.0f;
        rh.ray.flags = 0;
        rh.ray.id = 0;
        rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
        rh.hit.primID = RTC_INVALID_GEOMETRY_ID;
        rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
        rtcIntersect1(s->scene, &rh, NULL);
        prim[i] = rh.hit.geomID == RTC_INVALID_GEOMETRY_ID ? -1 : (int32_t)rh.hit.primID;
        u[i] = rh.hit.u;
        v[i] = rh.hit.v;
        tfar[i] = rh.ray.tfar;
    }
}
