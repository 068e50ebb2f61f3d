/* One simulation frame of ldpd.sim.physics (Road.act() then Road.step(dt)) in C, for numpy
 * states: the same arithmetic, operation for operation, as the array code in physics.py, so a
 * frame gives the same bits (tests/test_cframe.py). The array code is vectorised over vehicles,
 * which at the shapes of training (8 envs) and of the Safety Checker's rollouts is numpy call
 * overhead: ~450 calls a frame. Here a frame is one call, and the vehicles are taken one by one
 * in row order, as highway-env does (which is why the abort rule needs no special care).
 *
 * Built by ldpd.native with the system's C compiler (-O2 -ffp-contract=off: no fused
 * multiply-add, so products and sums round as numpy's do); loaded by ldpd.sim.cframe. Floating-point comparisons follow
 * numpy's maximum / minimum / clip, argmin (first minimum) and remainder.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Constants of physics.py, passed in by the loader (one source of truth): see cframe.py. */
enum {
    C_TAU_PURSUIT, C_KP_A, C_KP_HEADING, C_KP_LATERAL, C_MAX_STEERING, C_MAX_SPEED, C_MIN_SPEED,
    C_LANE_VEHICLE_LENGTH, C_NEIGHBOUR_MARGIN, C_NOT_ZERO_EPS, C_PI, C_TWO_PI, C_QUARTER_PI,
    H_ACC_MAX, H_COMFORT_ACC_MAX, H_DISTANCE_WANTED, H_TIME_WANTED, H_DELTA, H_POLITENESS,
    H_MIN_ACC_GAIN, H_MAX_BRAKING_IMPOSED, H_LANE_CHANGE_DELAY, H_TWO_SQRT_AB, N_DOUBLES
};

typedef struct {
    /* sizes */
    int64_t B, N, Mo, L;
    double dt;
    const double *c; /* N_DOUBLES constants */
    /* lanes [L] */
    const double *x0, *y0, *len, *wid, *amp, *puls, *phase, *speed_limit;
    const uint8_t *sine, *forbidden;
    const int64_t *road, *lid, *road_n, *side_left, *side_right, *graph_order;
    const int64_t *next_off;  /* [L + 1]: lane l's next roads are next_off[l] .. next_off[l+1] */
    const int64_t *road_off;  /* [roads + 1]: next road r's lanes are next_lanes[road_off[r]..] */
    const int64_t *next_lanes;
    const int64_t *road_lane; /* [roads, max_lanes]: lane row of (road, id), -1 if none */
    int64_t max_lanes, has_sine;
    /* static objects [Mo] */
    const double *obj_x, *obj_y, *obj_h, *obj_l, *obj_w;
    /* state [B * N] (mutable) */
    double *x, *y, *heading, *speed, *target_speed, *timer, *impact, *steering, *acceleration;
    const double *length, *width;
    const int8_t *kind;
    int64_t *lane, *target_lane;
    uint8_t *crashed, *present, *has_impact;
} Frame;

typedef struct {
    const Frame *f;
    int64_t BN, K;        /* vehicles, vehicles + objects (global object index space) */
    double *ox, *oy, *oc, *os, *ov, *ovx, *ovy; /* [K] */
    double *S;            /* [L, K]: longitudinal coordinates on every lane */
    uint8_t *on;          /* [L, K] */
    double *free_, *gap0, *x0e; /* [BN] */
} Ctx;

#define CST(f, k) ((f)->c[k])

static inline double np_max(double a, double b) { return (a >= b || isnan(a)) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || isnan(a)) ? a : b; }
static inline double np_clip(double x, double lo, double hi)
{
    double m = isnan(x) ? x : (x > lo ? x : lo);
    return isnan(m) ? m : (m < hi ? m : hi);
}
static inline double np_mod(double a, double b)
{
    double m = fmod(a, b);
    if (!b) return m;
    if (m) {
        if ((b < 0) != (m < 0)) m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

static inline double not_zero(const Frame *f, double x)
{
    double eps = CST(f, C_NOT_ZERO_EPS);
    return fabs(x) > eps ? x : (x >= 0 ? eps : -eps);
}

static inline double wrap_to_pi(const Frame *f, double x)
{
    return np_mod(x + CST(f, C_PI), CST(f, C_TWO_PI)) - CST(f, C_PI);
}

/* lane.local_coordinates of a point on lane l */
static inline void local(const Frame *f, int64_t l, double x, double y, double *s, double *r)
{
    *s = x - f->x0[l];
    *r = y - f->y0[l];
    if (f->has_sine && f->sine[l]) *r = *r - f->amp[l] * sin(f->puls[l] * *s + f->phase[l]);
}

static inline double heading_at(const Frame *f, int64_t l, double s)
{
    if (!f->has_sine || !f->sine[l]) return 0.0;
    return atan(f->amp[l] * f->puls[l] * cos(f->puls[l] * s + f->phase[l]));
}

static inline double lane_distance_l1(const Frame *f, int64_t l, double px, double py)
{
    double s, r;
    local(f, l, px, py, &s, &r);
    return fabs(r) + np_max(s - f->len[l], 0) + np_max(0 - s, 0);
}

static inline int reachable(const Frame *f, int64_t l, double x, double y)
{
    double s, r;
    if (l < 0) return 0;
    local(f, l, x, y, &s, &r);
    int close = (fabs(r) <= 2 * f->wid[l]) && (0 <= s) &&
                (s < f->len[l] + CST(f, C_LANE_VEHICLE_LENGTH));
    return !f->forbidden[l] && close;
}

static int64_t closest_lane(const Frame *f, double x, double y, double h)
{
    int64_t best = -1;
    double best_d = 0;
    double ang0 = fabs(wrap_to_pi(f, h)); /* a straight lane's: h - 0.0 is h */
    for (int64_t k = 0; k < f->L; k++) {
        int64_t l = f->graph_order[k];
        double s, r;
        local(f, l, x, y, &s, &r);
        double ang = (f->has_sine && f->sine[l]) ? fabs(wrap_to_pi(f, h - heading_at(f, l, s)))
                                                 : ang0;
        double d = fabs(r) + np_max(s - f->len[l], 0) + np_max(0 - s, 0) + 1.0 * ang;
        if (best < 0 || d < best_d) {
            best = l;
            best_d = d;
        }
    }
    return best;
}

/* ControlledVehicle.follow_road: past the target lane's end, the closest lane of the next road */
static void follow_road(const Frame *f, int64_t i)
{
    int64_t tl = f->target_lane[i];
    double s = f->x[i] - f->x0[tl];
    if (!(s > f->len[tl] - CST(f, C_LANE_VEHICLE_LENGTH) / 2)) return;
    int64_t r0 = f->next_off[tl], r1 = f->next_off[tl + 1];
    if (r0 == r1) return; /* no road leaves this lane's end node: stay */
    double lng, lat;
    local(f, tl, f->x[i], f->y[i], &lng, &lat);
    double px = f->x0[tl] + lng;
    double py = f->y0[tl] + ((f->has_sine && f->sine[tl])
                                 ? f->amp[tl] * sin(f->puls[tl] * lng + f->phase[tl]) : 0.0);
    int64_t best_lane = -1;
    double best_d = INFINITY;
    for (int64_t rr = r0; rr < r1; rr++) {
        const int64_t *lanes = f->next_lanes + f->road_off[rr];
        int64_t n = f->road_off[rr + 1] - f->road_off[rr];
        int64_t cand;
        double dist;
        if (n == f->road_n[tl]) { /* same lane count: keep the lane id */
            cand = lanes[f->lid[tl]];
            dist = lane_distance_l1(f, cand, px, py);
        } else { /* the closest lane (first minimum) */
            cand = lanes[0];
            dist = lane_distance_l1(f, lanes[0], px, py);
            for (int64_t k = 1; k < n; k++) {
                double d = lane_distance_l1(f, lanes[k], px, py);
                if (d < dist) {
                    dist = d;
                    cand = lanes[k];
                }
            }
        }
        if (dist < best_d) {
            best_lane = cand;
            best_d = dist;
        }
    }
    f->target_lane[i] = best_lane;
}

/* Road.neighbour_vehicles(vehicle e, lane): global indices, -1 for None */
static void neigh(const Ctx *c, int64_t e, int64_t lane, int64_t *front, int64_t *rear)
{
    const Frame *f = c->f;
    int64_t N = f->N, b = e / N, K = c->K;
    const double *S = c->S + lane * K;
    const uint8_t *on = c->on + lane * K;
    double se = S[e], fbest = INFINITY, rbest = -INFINITY;
    int64_t fr = -1, re = -1;
    for (int64_t k = 0; k < N + f->Mo; k++) {
        int64_t g = k < N ? b * N + k : c->BN + (k - N);
        if (g == e || !on[g]) continue;
        double so = S[g];
        if (se <= so) {
            if (so <= fbest) { /* the smallest, a later one wins ties */
                fbest = so;
                fr = g;
            }
        } else if (so > rbest) { /* so < se: the largest, the first wins ties */
            rbest = so;
            re = g;
        }
    }
    *front = fr;
    if (rear) *rear = re;
}

static inline double desired_gap(const Ctx *c, int64_t e, int64_t g)
{
    double ce = c->oc[e], se = c->os[e];
    double dv = (c->ovx[e] - c->ovx[g]) * ce + (c->ovy[e] - c->ovy[g]) * se;
    return c->gap0[e] + c->ov[e] * dv / CST(c->f, H_TWO_SQRT_AB);
}

/* IDMVehicle.acceleration(ego, front) with the HVs' parameters; 0 for no ego or an obstacle */
static double idm(const Ctx *c, int64_t ego, int64_t front)
{
    if (ego < 0 || ego >= c->BN) return 0.0;
    if (front < 0) return c->free_[ego] - 0.0;
    double x0 = c->x0e[ego];
    double d = (c->ox[front] - x0) - (c->ox[ego] - x0);
    double q = desired_gap(c, ego, front) / not_zero(c->f, d);
    return c->free_[ego] - CST(c->f, H_COMFORT_ACC_MAX) * (q * q);
}

static void mobil(const Ctx *c, int64_t e)
{
    const Frame *f = c->f;
    int64_t lane_e = f->lane[e], op, of;
    neigh(c, e, lane_e, &op, &of);
    double self_a = idm(c, e, op), of_a = idm(c, of, e), of_pred_a = idm(c, of, op);
    int moving = fabs(f->speed[e]) >= 1;
    int64_t new_t = f->target_lane[e];
    int64_t sides[2] = {f->side_left[lane_e], f->side_right[lane_e]};
    for (int k = 0; k < 2; k++) { /* left then right: right wins if both pass */
        int64_t cl = sides[k], np_, nf;
        if (cl < 0) continue;
        neigh(c, e, cl, &np_, &nf);
        double nf_a = idm(c, nf, np_), nf_pred_a = idm(c, nf, e), self_pred_a = idm(c, e, np_);
        int ok = moving && reachable(f, cl, f->x[e], f->y[e]);
        ok = ok && !(nf_pred_a < -CST(f, H_MAX_BRAKING_IMPOSED));
        double jerk = self_pred_a - self_a
                      + CST(f, H_POLITENESS) * (nf_pred_a - nf_a + of_pred_a - of_a);
        ok = ok && !(jerk < CST(f, H_MIN_ACC_GAIN));
        if (ok) new_t = cl;
    }
    f->target_lane[e] = new_t;
}

/* the abort rule: a lane change on the same road is aborted if another vehicle, not on that
 * lane, targets it and is 0 < d < d* ahead. Earlier rows have acted this frame, later ones
 * still show the target they had: both are what target_lane holds when row j is taken. */
static void abort_rule(const Ctx *c, int64_t j)
{
    const Frame *f = c->f;
    int64_t N = f->N, b0 = j / N * N, tj = f->target_lane[j];
    double x0 = f->x0[f->lane[j]];
    for (int64_t v = b0; v < b0 + N; v++) {
        if (v == j || !f->present[v] || f->lane[v] == tj || f->target_lane[v] != tj) continue;
        double d = (f->x[v] - x0) - (f->x[j] - x0);
        if (0 < d && d < desired_gap(c, j, v)) {
            f->target_lane[j] = f->lane[j];
            return;
        }
    }
}

static double steering(const Frame *f, int64_t i)
{
    int64_t tl = f->target_lane[i];
    double v = f->speed[i], h = f->heading[i], lng, lat;
    local(f, tl, f->x[i], f->y[i], &lng, &lat);
    double fut = heading_at(f, tl, lng + v * CST(f, C_TAU_PURSUIT));
    double nz = not_zero(f, v);
    double head_cmd = asin(np_clip(-CST(f, C_KP_LATERAL) * lat / nz, -1, 1));
    double head_ref = fut + np_clip(head_cmd, -CST(f, C_QUARTER_PI), CST(f, C_QUARTER_PI));
    double rate = CST(f, C_KP_HEADING) * wrap_to_pi(f, head_ref - h);
    double slip = asin(np_clip(f->length[i] / 2 / nz * rate, -1, 1));
    double steer = atan(2 * tan(slip));
    return np_clip(steer, -CST(f, C_MAX_STEERING), CST(f, C_MAX_STEERING));
}

static int act(const Frame *f)
{
    int64_t BN = f->B * f->N, K = BN + f->Mo, L = f->L;
    Ctx c;
    c.f = f;
    c.BN = BN;
    c.K = K;
    double *buf = malloc(sizeof(double) * (7 * K + L * K + 3 * BN));
    uint8_t *on = malloc((size_t)(L * K));
    if (!buf || !on) {
        free(buf);
        free(on);
        return -1;
    }
    c.ox = buf; c.oy = c.ox + K; c.oc = c.oy + K; c.os = c.oc + K; c.ov = c.os + K;
    c.ovx = c.ov + K; c.ovy = c.ovx + K; c.S = c.ovy + K;
    c.free_ = c.S + L * K; c.gap0 = c.free_ + BN; c.x0e = c.gap0 + BN; c.on = on;
    for (int64_t g = 0; g < K; g++) {
        int veh = g < BN;
        double h = veh ? f->heading[g] : f->obj_h[g - BN];
        c.ox[g] = veh ? f->x[g] : f->obj_x[g - BN];
        c.oy[g] = veh ? f->y[g] : f->obj_y[g - BN];
        c.ov[g] = veh ? f->speed[g] : 0.0;
        c.oc[g] = cos(h);
        c.os[g] = sin(h);
        c.ovx[g] = c.ov[g] * c.oc[g];
        c.ovy[g] = c.ov[g] * c.os[g];
    }
    for (int64_t l = 0; l < L; l++) {
        double lo = -CST(f, C_LANE_VEHICLE_LENGTH), hi = f->len[l] + CST(f, C_LANE_VEHICLE_LENGTH);
        double half = f->wid[l] / 2 + CST(f, C_NEIGHBOUR_MARGIN);
        for (int64_t g = 0; g < K; g++) {
            double s, r;
            local(f, l, c.ox[g], c.oy[g], &s, &r);
            c.S[l * K + g] = s;
            c.on[l * K + g] = (fabs(r) <= half) && (lo <= s) && (s < hi) &&
                              (g >= BN || f->present[g]);
        }
    }
    double A = CST(f, H_COMFORT_ACC_MAX);
    for (int64_t i = 0; i < BN; i++) {
        double v0 = np_clip(f->target_speed[i], 0, f->speed_limit[f->lane[i]]);
        c.free_[i] = A * (1 - pow(np_max(f->speed[i], 0) / fabs(not_zero(f, v0)), CST(f, H_DELTA)));
        c.gap0[i] = CST(f, H_DISTANCE_WANTED) + f->speed[i] * CST(f, H_TIME_WANTED);
        c.x0e[i] = f->x0[f->lane[i]];
    }
    for (int64_t i = 0; i < BN; i++) { /* Road.act(): row order */
        if (!f->present[i]) continue;
        int hv = f->kind[i] == 1, crashed = f->crashed[i];
        if (hv && crashed) continue; /* IDMVehicle.act returns early when crashed */
        follow_road(f, i);
        if (hv) {
            if (f->lane[i] != f->target_lane[i]) {
                if (f->road[f->lane[i]] == f->road[f->target_lane[i]]) abort_rule(&c, i);
            } else if (CST(f, H_LANE_CHANGE_DELAY) < f->timer[i]) { /* utils.do_every */
                f->timer[i] = 0.0;
                mobil(&c, i);
            }
        }
        f->steering[i] = steering(f, i);
        if (!hv) {
            f->acceleration[i] = CST(f, C_KP_A) * (f->target_speed[i] - f->speed[i]);
        } else {
            int64_t fr;
            neigh(&c, i, f->lane[i], &fr, NULL);
            double acc = idm(&c, i, fr);
            if (f->lane[i] != f->target_lane[i]) {
                neigh(&c, i, f->target_lane[i], &fr, NULL);
                acc = np_min(acc, idm(&c, i, fr));
            }
            f->acceleration[i] = np_clip(acc, -CST(f, H_ACC_MAX), CST(f, H_ACC_MAX));
        }
    }
    free(buf);
    free(on);
    return 0;
}

static const int EDGE_END[8] = {1, 2, 3, 0, 5, 6, 7, 4};

static void polygon(double x, double y, double h, double l, double w, double *px, double *py)
{
    double hl = l / 2, hw = w / 2;
    double cx[4] = {-hl, -hl, hl, hl}, cy[4] = {-hw, hw, hw, -hw};
    double c = cos(h), s = sin(h);
    for (int k = 0; k < 4; k++) {
        px[k] = c * cx[k] - s * cy[k] + x;
        py[k] = s * cx[k] + c * cy[k] + y;
    }
}

/* utils.are_polygons_intersecting for one pair, as physics._sat */
static void sat(const double *pxa, const double *pya, const double *pxb, const double *pyb,
                const double *da, const double *db, int *inter, int *will, double *tr)
{
    double px[8], py[8], nx[8], ny[8], mina[8], maxa[8], minb[8], maxb[8], dist[8];
    for (int k = 0; k < 4; k++) {
        px[k] = pxa[k]; py[k] = pya[k]; px[4 + k] = pxb[k]; py[4 + k] = pyb[k];
    }
    for (int k = 0; k < 8; k++) {
        double ex = -(py[EDGE_END[k]] - py[k]), ey = px[EDGE_END[k]] - px[k];
        double nrm = sqrt(ex * ex + ey * ey);
        nx[k] = ex / nrm;
        ny[k] = ey / nrm;
    }
    int all_static = 1, all_will = 1;
    double rd0 = da[0] - db[0], rd1 = da[1] - db[1];
    for (int k = 0; k < 8; k++) {
        double p[8];
        for (int q = 0; q < 8; q++) p[q] = px[q] * nx[k] + py[q] * ny[k];
        mina[k] = np_min(np_min(p[0], p[1]), np_min(p[2], p[3]));
        maxa[k] = np_max(np_max(p[0], p[1]), np_max(p[2], p[3]));
        minb[k] = np_min(np_min(p[4], p[5]), np_min(p[6], p[7]));
        maxb[k] = np_max(np_max(p[4], p[5]), np_max(p[6], p[7]));
        double st = mina[k] < minb[k] ? minb[k] - maxa[k] : mina[k] - maxb[k];
        all_static = all_static && (st <= 0);
        double vp = nx[k] * rd0 + ny[k] * rd1;
        double mina2 = vp < 0 ? mina[k] + vp : mina[k];
        double maxa2 = vp < 0 ? maxa[k] : maxa[k] + vp;
        dist[k] = mina2 < minb[k] ? minb[k] - maxa2 : mina2 - maxb[k];
        all_will = all_will && (dist[k] <= 0);
    }
    *inter = all_static;
    *will = all_will;
    int kk = 0;
    for (int k = 1; k < 8; k++)
        if (fabs(dist[k]) < fabs(dist[kk])) kk = k;
    double sa0 = ((pxa[0] + pxa[1]) + pxa[2]) + pxa[3], sa1 = ((pya[0] + pya[1]) + pya[2]) + pya[3];
    double sb0 = ((pxb[0] + pxb[1]) + pxb[2]) + pxb[3], sb1 = ((pyb[0] + pyb[1]) + pyb[2]) + pyb[3];
    double dc0 = (sa0 - sb0) * 0.25, dc1 = (sa1 - sb1) * 0.25;
    double mag = fabs(dist[kk]) * (dc0 * nx[kk] + dc1 * ny[kk] > 0 ? 1.0 : -1.0);
    tr[0] = mag * nx[kk];
    tr[1] = mag * ny[kk];
}

/* Road.step's handle_collisions: in each block, (i, j > i) then (i, object), in row order.
 * Every footprint, its half diagonal and its displacement are computed once (the array code
 * computes them for the vehicles of the pairs that pass the distance test: the same values). */
static int collisions(const Frame *f)
{
    int64_t N = f->N, BN = f->B * f->N, Mo = f->Mo, K = BN + Mo;
    double dt = f->dt;
    double *buf = malloc(sizeof(double) * 13 * K);
    if (!buf) return -1;
    double *px = buf, *py = px + 4 * K, *hd = py + 4 * K, *dx_ = hd + K, *dy_ = dx_ + K,
           *ox = dy_ + K, *oy = ox + K;
    for (int64_t g = 0; g < K; g++) {
        int veh = g < BN;
        int64_t m = g - BN;
        double x = veh ? f->x[g] : f->obj_x[m], y = veh ? f->y[g] : f->obj_y[m];
        double h = veh ? f->heading[g] : f->obj_h[m], l = veh ? f->length[g] : f->obj_l[m];
        double w = veh ? f->width[g] : f->obj_w[m], v = veh ? f->speed[g] : 0.0;
        ox[g] = x;
        oy[g] = y;
        hd[g] = sqrt(l * l + w * w) / 2;
        polygon(x, y, h, l, w, px + 4 * g, py + 4 * g);
        dx_[g] = v * cos(h) * dt;
        dy_[g] = v * sin(h) * dt;
    }
    for (int64_t b = 0; b < f->B; b++) {
        for (int64_t li = 0; li < N; li++) {
            int64_t a = b * N + li;
            if (!f->present[a]) continue;
            double da[2] = {dx_[a], dy_[a]};
            for (int64_t k = li + 1; k < N + Mo; k++) {
                int64_t g = k < N ? b * N + k : BN + (k - N);
                if (g < BN && !f->present[g]) continue;
                double dx = ox[g] - ox[a], dy = oy[g] - oy[a];
                double reach = (hd[a] * 2 + hd[g] * 2) / 2 + f->speed[a] * dt;
                if (sqrt(dx * dx + dy * dy) > reach) continue;
                double db[2] = {dx_[g], dy_[g]}, tr[2];
                int inter, will;
                sat(px + 4 * a, py + 4 * a, px + 4 * g, py + 4 * g, da, db, &inter, &will, tr);
                if (!will) continue;
                if (g < BN) {
                    f->impact[2 * a] = tr[0] / 2;
                    f->impact[2 * a + 1] = tr[1] / 2;
                    f->impact[2 * g] = -tr[0] / 2;
                    f->impact[2 * g + 1] = -tr[1] / 2;
                    f->has_impact[g] = 1;
                } else {
                    f->impact[2 * a] = tr[0];
                    f->impact[2 * a + 1] = tr[1];
                }
                f->has_impact[a] = 1;
                if (inter) {
                    f->crashed[a] = 1;
                    if (g < BN) f->crashed[g] = 1;
                }
            }
        }
    }
    free(buf);
    return 0;
}

static int step(const Frame *f)
{
    int64_t BN = f->B * f->N;
    double dt = f->dt, vmax = CST(f, C_MAX_SPEED), vmin = CST(f, C_MIN_SPEED);
    for (int64_t i = 0; i < BN; i++) {
        int pres = f->present[i];
        if (pres && f->kind[i] == 1) f->timer[i] = f->timer[i] + dt; /* IDMVehicle.step */
        /* Vehicle.clip_actions: a crashed vehicle brakes to a stop, straight */
        int cr = f->crashed[i];
        double steer = cr ? 0.0 : f->steering[i];
        double v = f->speed[i];
        double acc = cr ? -1.0 * v : f->acceleration[i];
        acc = v > vmax ? np_min(acc, 1.0 * (vmax - v)) : (v < vmin ? np_max(acc, 1.0 * (vmin - v)) : acc);
        if (!pres) continue;
        f->steering[i] = steer;
        f->acceleration[i] = acc;
        /* Vehicle.step: kinematic bicycle, then the pending impact */
        double beta = atan(1.0 / 2 * tan(steer));
        double hb = f->heading[i] + beta;
        double nx = f->x[i] + v * cos(hb) * dt;
        double ny = f->y[i] + v * sin(hb) * dt;
        if (f->has_impact[i]) {
            nx = nx + f->impact[2 * i];
            ny = ny + f->impact[2 * i + 1];
            f->crashed[i] = 1;
            f->has_impact[i] = 0;
        }
        double nh = f->heading[i] + v * sin(beta) / (f->length[i] / 2) * dt;
        f->x[i] = nx;
        f->y[i] = ny;
        f->heading[i] = nh;
        f->speed[i] = v + acc * dt;
    }
    for (int64_t i = 0; i < BN; i++) /* on_state_update */
        if (f->present[i]) f->lane[i] = closest_lane(f, f->x[i], f->y[i], f->heading[i]);
    if (f->N == 0 || (f->N == 1 && f->Mo == 0)) return 0;
    return collisions(f);
}

/* n frames in place, each Road.act() then Road.step(dt). Returns 0, or -1 when out of memory. */
int ldpd_frame(const Frame *f, int64_t n)
{
    if (f->B * f->N == 0) return 0;
    for (int64_t k = 0; k < n; k++)
        if (act(f) || step(f)) return -1;
    return 0;
}

/* MDPVehicle.act(action) for the alive agents (physics._apply_actions_inplace after its
 * checks): follow_road, then FASTER / SLOWER from the current speed's index, LANE_LEFT /
 * LANE_RIGHT relative to the target lane if reachable. codes: FASTER, SLOWER, LEFT, RIGHT. */
void ldpd_apply_actions(const Frame *f, const int64_t *rows, const int64_t *acts, int64_t n,
                        const double *ts, int64_t n_speeds, int64_t *speed_index,
                        const int64_t *codes)
{
    for (int64_t k = 0; k < n; k++)
        follow_road(f, rows[k]);
    for (int64_t k = 0; k < n; k++) {
        int64_t i = rows[k], a = acts[k];
        if (a == codes[0] || a == codes[1]) {
            double x = (f->speed[i] - ts[0]) / (ts[n_speeds - 1] - ts[0]);
            double r = np_clip(rint(x * (double)(n_speeds - 1)), 0, (double)(n_speeds - 1));
            int64_t idx = (int64_t)r + (a == codes[0] ? 1 : -1);
            idx = idx < 0 ? 0 : (idx > n_speeds - 1 ? n_speeds - 1 : idx);
            speed_index[i] = idx;
            f->target_speed[i] = ts[idx];
        } else if (a == codes[2] || a == codes[3]) {
            int64_t t = f->target_lane[i];
            int64_t id = f->lid[t] + (a == codes[3] ? 1 : -1), hi = f->road_n[t] - 1;
            id = id < 0 ? 0 : (id > hi ? hi : id);
            int64_t nl = f->road_lane[f->road[t] * f->max_lanes + id];
            if (reachable(f, nl, f->x[i], f->y[i])) f->target_lane[i] = nl;
        }
    }
}

int ldpd_frame_abi(void) { return (int)sizeof(Frame); }
