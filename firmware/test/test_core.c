/* Host unit tests of the portable core (protocol, control table, motion, watchdog, settings),
 * against a fake HAL that records what the core asks of the hardware. Run from
 * tests/test_firmware_core.py. `test_core crc HEX...` prints CRCs and `test_core status ID HEX`
 * prints a status packet, so pytest can check them against dynamixel_sdk's own functions. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "bridge.h"
#include "dxl.h"
#include "frames.h"
#include "hal.h"
#include "servo.h"
#include "show.h"

/* --- the fake HAL -------------------------------------------------------------------------- */

#define CHANNELS 12
#define FRAME_US 20000u
static uint8_t tx[4096];
static unsigned n_tx;
static uint16_t pwm[CHANNELS];
static uint8_t fault[CHANNELS];
static uint8_t ee[4096];
static uint32_t now_ms;
static uint32_t clock_base; /* the board clock at now_ms 0: near 2^32 to test its wrap */
static uint32_t clock_extra_us; /* within the period: where a packet lands in it */
static int baud_set = -1;
static unsigned delay_units, flushes;

uint8_t hal_channel_count(void) { return CHANNELS; }
uint32_t hal_frame_us(void) { return FRAME_US; }
void hal_pwm(uint8_t channel, uint16_t pulse_x16) { pwm[channel] = pulse_x16; }
uint8_t hal_output_fault(uint8_t channel) { return fault[channel]; }
void hal_put(uint8_t byte) { if (n_tx < sizeof tx) tx[n_tx++] = byte; }
void hal_flush(void) { flushes++; }
void hal_set_baud(uint8_t code) { baud_set = code; }
void hal_delay_2us(uint8_t n) { delay_units += n; }
uint32_t hal_ms(void) { return now_ms; }
static unsigned services; /* hal_service calls: one before each answer */
void hal_service(void) { services++; }
static uint8_t show_area[512];
static uint32_t show_size; /* 0: the target has no show area */
static uint8_t trigger_pin, cue_pin;
uint8_t hal_show_byte(uint32_t offset) { return offset < show_size ? show_area[offset] : 0xFF; }
uint32_t hal_show_size(void) { return show_size; }
uint8_t hal_trigger(void) { return trigger_pin; }
void hal_show_cue(uint8_t on) { cue_pin = on; }
/* periods start at clock_base + k · FRAME_US; run_frames steps at each period's start */
void hal_clock(uint32_t *now_us, uint32_t *period_start_us)
{
    uint32_t since = now_ms * 1000u + clock_extra_us;
    *period_start_us = clock_base + since / FRAME_US * FRAME_US;
    *now_us = clock_base + since;
}
uint8_t hal_ee_read(uint16_t address) { return ee[address]; }
uint8_t hal_ee_ready(void) { return 1; }
void hal_ee_write(uint16_t address, uint8_t value) { ee[address] = value; }

/* --- a tiny test runner -------------------------------------------------------------------- */

static int failures, checks;
#define CHECK(cond)                                                                 \
    do {                                                                            \
        checks++;                                                                   \
        if (!(cond)) {                                                              \
            failures++;                                                             \
            printf("FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);                  \
        }                                                                           \
    } while (0)
#define CHECK_EQ(a, b)                                                              \
    do {                                                                            \
        long long a_ = (long long)(a), b_ = (long long)(b);                         \
        checks++;                                                                   \
        if (a_ != b_) {                                                             \
            failures++;                                                             \
            printf("FAIL %s:%d: %s == %lld, expected %lld\n", __FILE__, __LINE__, #a, a_, b_); \
        }                                                                           \
    } while (0)

/* An instruction packet, stuffed, written independently of the core's writer. */
static unsigned build(uint8_t *out, uint8_t id, uint8_t inst, const uint8_t *params, unsigned n)
{
    uint8_t body[600];
    unsigned m = 0, run = 0;
    body[m++] = inst;
    for (unsigned i = 0; i < n; i++) {
        body[m++] = params[i];
        run = params[i] == 0xFF ? (run == 1 ? 2 : 1) : (params[i] == 0xFD && run == 2) ? 3 : 0;
        if (run == 3) {
            body[m++] = 0xFD;
            run = 0;
        }
    }
    unsigned len = m + 2, k = 0;
    out[k++] = 0xFF; out[k++] = 0xFF; out[k++] = 0xFD; out[k++] = 0x00;
    out[k++] = id; out[k++] = (uint8_t)(len & 0xFF); out[k++] = (uint8_t)(len >> 8);
    memcpy(out + k, body, m);
    k += m;
    uint16_t crc = dxl_crc(0, out, (uint16_t)k);
    out[k++] = (uint8_t)(crc & 0xFF);
    out[k++] = (uint8_t)(crc >> 8);
    return k;
}

static void send(uint8_t id, uint8_t inst, const uint8_t *params, unsigned n)
{
    uint8_t pkt[700];
    unsigned k = build(pkt, id, inst, params, n);
    for (unsigned i = 0; i < k; i++)
        bridge_byte(pkt[i]);
}

/* Status packets the core sent since the last call, parsed back with the core's own parser. */
typedef struct {
    uint8_t id, error;
    uint16_t n;
    uint8_t params[256];
} status_t;

static int replies(status_t *out, int max)
{
    static dxl_parser_t p;
    int count = 0;
    dxl_parser_init(&p);
    for (unsigned i = 0; i < n_tx; i++) {
        if (dxl_parse(&p, tx[i]) && count < max) {
            CHECK(p.crc_ok);
            CHECK_EQ(p.instruction, DXL_STATUS);
            out[count].id = p.id;
            out[count].error = p.params[0];
            out[count].n = (uint16_t)(p.n_params - 1);
            memcpy(out[count].params, p.params + 1, p.n_params - 1);
            count++;
        }
    }
    n_tx = 0;
    return count;
}

static void write_reg(uint8_t id, uint16_t address, int32_t value, unsigned size)
{
    uint8_t q[6] = {(uint8_t)address, (uint8_t)(address >> 8)};
    for (unsigned k = 0; k < size; k++)
        q[2 + k] = (uint8_t)((uint32_t)value >> (8 * k));
    send(id, DXL_WRITE, q, 2 + size);
}

static uint8_t write_result(uint8_t id, uint16_t address, int32_t value, unsigned size)
{
    status_t r[2];
    write_reg(id, address, value, size);
    int n = replies(r, 2);
    CHECK_EQ(n, 1);
    return n == 1 ? (uint8_t)(r[0].error & 0x7F) : 0xFF;
}

static int32_t read_reg(uint8_t id, uint16_t address, unsigned size)
{
    uint8_t q[4] = {(uint8_t)address, (uint8_t)(address >> 8), (uint8_t)size, 0};
    status_t r[2];
    send(id, DXL_READ, q, 4);
    int n = replies(r, 2);
    CHECK_EQ(n, 1);
    if (n != 1 || r[0].n != size)
        return -999999;
    uint32_t v = 0;
    for (unsigned k = 0; k < size; k++)
        v |= (uint32_t)r[0].params[k] << (8 * k);
    return size == 4 ? (int32_t)v : size == 2 ? (int32_t)(int16_t)v : (int32_t)v;
}

static void fresh(void)
{
    memset(ee, 0xFF, sizeof ee); /* an erased EEPROM */
    memset(fault, 0, sizeof fault);
    now_ms = 0;
    clock_extra_us = 0;
    show_size = 0;
    trigger_pin = cue_pin = 0;
    n_tx = 0;
    delay_units = flushes = 0;
    bridge_init();
}

static void run_frames(unsigned n)
{
    for (unsigned i = 0; i < n; i++) {
        now_ms += FRAME_US / 1000;
        bridge_frames(1);
    }
}

/* --- protocol ------------------------------------------------------------------------------ */

static void test_crc(void)
{
    /* the e-manual's PING of ID 1: FF FF FD 00 01 03 00 01 19 4E */
    const uint8_t ping[] = {0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01};
    CHECK_EQ(dxl_crc(0, ping, sizeof ping), 0x4E19);
}

static void test_parser(void)
{
    dxl_parser_t p;
    const uint8_t stream[] = {0x00, 0xFF, 0x12, 0xFF, 0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E};
    int done = 0;
    dxl_parser_init(&p);
    for (unsigned i = 0; i < sizeof stream; i++)
        done += dxl_parse(&p, stream[i]);
    CHECK_EQ(done, 1);
    CHECK_EQ(p.id, 1);
    CHECK_EQ(p.instruction, DXL_PING);
    CHECK_EQ(p.n_params, 0);
    CHECK(p.crc_ok);

    /* a bad CRC is reported, not hidden */
    const uint8_t bad[] = {0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4F};
    done = 0;
    for (unsigned i = 0; i < sizeof bad; i++)
        done += dxl_parse(&p, bad[i]);
    CHECK_EQ(done, 1);
    CHECK(!p.crc_ok);

    /* a packet cut short by a new header: the new one is parsed */
    uint8_t cut[40];
    const uint8_t rd[] = {0x84, 0x00, 0x04, 0x00};
    unsigned k = build(cut, 2, DXL_READ, rd, 4);
    unsigned total = 0;
    uint8_t two[80];
    memcpy(two, cut, 8); /* header, ID, LEN, INST, one parameter */
    total = 8 + build(two + 8, 3, DXL_PING, NULL, 0);
    done = 0;
    for (unsigned i = 0; i < total; i++)
        done += dxl_parse(&p, two[i]);
    CHECK_EQ(done, 1);
    CHECK_EQ(p.id, 3);
    CHECK(p.crc_ok);
    (void)k;

    /* stuffing: parameters holding FF FF FD come back whole */
    const uint8_t data[] = {0x74, 0x00, 0xFF, 0xFF, 0xFD, 0xFF, 0xFF, 0xFD, 0xFD};
    uint8_t pkt[40];
    k = build(pkt, 5, DXL_WRITE, data, sizeof data);
    CHECK_EQ(k, 7 + 1 + sizeof data + 2 + 2); /* two stuffing bytes */
    done = 0;
    for (unsigned i = 0; i < k; i++)
        done += dxl_parse(&p, pkt[i]);
    CHECK_EQ(done, 1);
    CHECK(p.crc_ok);
    CHECK_EQ(p.n_params, sizeof data);
    CHECK(memcmp(p.params, data, sizeof data) == 0);

    /* longer than the buffer: skipped, and the next packet still parses */
    uint8_t big[DXL_RX_MAX + 20];
    memset(big, 0x11, sizeof big);
    uint8_t longpkt[DXL_RX_MAX + 40];
    k = build(longpkt, 1, DXL_WRITE, big, sizeof big);
    done = 0;
    for (unsigned i = 0; i < k; i++)
        done += dxl_parse(&p, longpkt[i]);
    for (unsigned i = 0; i < sizeof stream; i++)
        done += dxl_parse(&p, stream[i]);
    CHECK_EQ(done, 1);
    CHECK_EQ(p.instruction, DXL_PING);
}

static uint8_t sink_buf[64];
static unsigned sink_n;
static void sink(uint8_t b) { sink_buf[sink_n++] = b; }

static void test_status_writer(void)
{
    const uint8_t params[] = {0xFF, 0xFF, 0xFD, 0x01};
    sink_n = 0;
    dxl_send_status(sink, 7, 0x80, params, sizeof params);
    /* FF FF FD 00 07 LEN=9: 55 80 FF FF FD FD 01 CRC CRC */
    CHECK_EQ(sink_n, 7 + 9);
    CHECK_EQ(sink_buf[5], 9);
    CHECK_EQ(sink_buf[11], 0xFD);
    CHECK_EQ(sink_buf[12], 0xFD);
    CHECK_EQ(dxl_crc(0, sink_buf, (uint16_t)(sink_n - 2)), (uint16_t)(sink_buf[sink_n - 2] | sink_buf[sink_n - 1] << 8));
}

/* --- instructions -------------------------------------------------------------------------- */

static void test_ping_and_broadcast(void)
{
    status_t r[CHANNELS + 2];
    fresh();
    send(1, DXL_PING, NULL, 0);
    /* exact bytes: FF FF FD 00 01 07 00 55 00 57 50 01 CRC */
    CHECK_EQ(n_tx, 14);
    CHECK_EQ(tx[9], 0x57);
    CHECK_EQ(tx[10], 0x50);
    CHECK_EQ(tx[11], SERVO_FIRMWARE_VERSION);
    n_tx = 0;
    send(99, DXL_PING, NULL, 0);
    CHECK_EQ(n_tx, 0); /* nobody has ID 99 */

    CHECK_EQ(write_result(3, REG_ID, 40, 1), DXL_OK);
    CHECK_EQ(write_result(4, REG_ID, 2, 1), DXL_ERR_DATA_RANGE); /* channel 1 has ID 2 */
    send(DXL_BROADCAST, DXL_PING, NULL, 0);
    int n = replies(r, CHANNELS + 2);
    CHECK_EQ(n, CHANNELS);
    for (int i = 1; i < n; i++)
        CHECK(r[i].id > r[i - 1].id);
    CHECK_EQ(r[n - 1].id, 40);

    /* broadcast WRITE and SYNC WRITE: no answers */
    const uint8_t bw[] = {68, 0, 2};
    send(DXL_BROADCAST, DXL_WRITE, bw, 3);
    CHECK_EQ(n_tx, 0);
}

static void test_status_return_level(void)
{
    fresh();
    CHECK_EQ(write_result(1, 68, 1, 1), DXL_OK); /* answered: the level is decided before the write */
    write_reg(1, 68, 0, 1);
    CHECK_EQ(n_tx, 0); /* level 1: writes are not answered */
    const uint8_t rd[] = {0, 0, 2, 0};
    send(1, DXL_READ, rd, 4);
    CHECK_EQ(n_tx, 0); /* level 0: reads neither */
    send(1, DXL_PING, NULL, 0);
    CHECK(n_tx > 0); /* PING always */
    n_tx = 0;
}

static void test_table_rules(void)
{
    fresh();
    CHECK_EQ(read_reg(1, 0, 2), SERVO_MODEL_NUMBER);
    CHECK_EQ(read_reg(1, 62, 1), 0);
    CHECK_EQ(read_reg(5, 62, 1), 4);
    CHECK_EQ(read_reg(1, 132, 4), 2048);
    CHECK_EQ(write_result(1, 0, 5, 2), DXL_ERR_ACCESS);          /* read-only */
    CHECK_EQ(write_result(1, 14, 5, 1), DXL_ERR_DATA_LENGTH);    /* half a register */
    CHECK_EQ(write_result(1, 14, 400, 2), DXL_ERR_DATA_RANGE);   /* pulse below 500 µs */
    CHECK_EQ(write_result(1, 11, 1, 1), DXL_ERR_DATA_RANGE);     /* only position control */
    CHECK_EQ(write_result(1, SERVO_TABLE_SIZE - 1, 1, 2), DXL_ERR_ACCESS); /* past the table */
    CHECK_EQ(write_result(1, 12, 1, 1), DXL_ERR_ACCESS);         /* no register there */
    CHECK_EQ(write_result(1, 52, 1000, 4), DXL_OK);
    CHECK_EQ(write_result(1, 48, 3000, 4), DXL_OK);
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(write_result(1, 116, 999, 4), DXL_ERR_DATA_LIMIT);  /* below Min Position Limit */
    CHECK_EQ(write_result(1, 116, 2500, 4), DXL_OK);
    CHECK_EQ(write_result(1, 48, 3500, 4), DXL_ERR_ACCESS);      /* EEPROM while torque is on */
    CHECK_EQ(write_result(1, 64, 0, 1), DXL_OK);
    /* an invalid block changes nothing: min 1600 (ok alone) with max 1400 (below it) */
    uint8_t blk[8] = {14, 0, 0x40, 0x06, 0x78, 0x05};
    status_t r[2];
    send(1, DXL_WRITE, blk, 6);
    CHECK_EQ(replies(r, 2), 1);
    CHECK_EQ(r[0].error, DXL_ERR_DATA_RANGE);
    CHECK_EQ(read_reg(1, 14, 2), 1000);
    CHECK_EQ(read_reg(1, 16, 2), 2000);
    /* unknown instruction */
    send(1, DXL_ACTION, NULL, 0);
    CHECK_EQ(replies(r, 2), 1);
    CHECK_EQ(r[0].error, DXL_ERR_INSTRUCTION);
    /* bad CRC to a known ID: a CRC error status */
    uint8_t pkt[20];
    unsigned k = build(pkt, 1, DXL_PING, NULL, 0);
    pkt[k - 1] ^= 0x55;
    for (unsigned i = 0; i < k; i++)
        bridge_byte(pkt[i]);
    CHECK_EQ(replies(r, 2), 1);
    CHECK_EQ(r[0].error, DXL_ERR_CRC);
}

static void test_sync_read_write(void)
{
    status_t r[8];
    fresh();
    const uint8_t tq[] = {64, 0, 1, 0, 3, 1, 1, 1, 2, 1};
    send(DXL_BROADCAST, DXL_SYNC_WRITE, tq, sizeof tq);
    CHECK_EQ(n_tx, 0);
    const uint8_t sr[] = {64, 0, 1, 0, 3, 50, 1, 2};
    services = 0;
    send(DXL_BROADCAST, DXL_SYNC_READ, sr, sizeof sr);
    int n = replies(r, 8);
    CHECK_EQ(n, 3); /* 50 is nobody */
    CHECK_EQ(services, 3); /* a due motion step goes before each answer */
    CHECK_EQ(r[0].id, 3);
    CHECK_EQ(r[1].id, 1);
    CHECK_EQ(r[2].id, 2);
    for (int i = 0; i < n; i++) {
        CHECK_EQ(r[i].n, 1);
        CHECK_EQ(r[i].params[0], 1);
    }
    /* the driver's state block: 126..146 */
    const uint8_t blk[] = {126, 0, 21, 0, 1};
    send(DXL_BROADCAST, DXL_SYNC_READ, blk, sizeof blk);
    CHECK_EQ(replies(r, 8), 1);
    CHECK_EQ(r[0].n, 21);
    CHECK_EQ(r[0].params[132 - 126] | r[0].params[133 - 126] << 8, 2048);
}

static void test_return_delay_and_baud(void)
{
    fresh();
    CHECK_EQ(baud_set, DEFAULT_BAUD);
    CHECK_EQ(write_result(2, 9, 100, 1), DXL_OK);
    delay_units = 0;
    send(2, DXL_PING, NULL, 0);
    CHECK_EQ(delay_units, 100);
    n_tx = 0;
    CHECK_EQ(write_result(1, REG_BAUD_RATE, 1, 1), DXL_OK);
    CHECK_EQ(baud_set, 1);               /* switched once the status had gone */
    CHECK_EQ(read_reg(5, REG_BAUD_RATE, 1), 1); /* board-wide */
    CHECK_EQ(write_result(1, REG_BAUD_RATE, 5, 1), DXL_ERR_DATA_RANGE); /* 3 Mbps: not at 16 MHz */
}

/* --- motion -------------------------------------------------------------------------------- */

static void test_pulse_mapping(void)
{
    fresh();
    servo_t *sv = &servos[0];
    CHECK_EQ(servo_pulse_for(sv, 2048L << 16), 1500 * 16);
    CHECK_EQ(servo_pulse_for(sv, (2048L + 512) << 16), 2000 * 16); /* 45°: 500 µs */
    CHECK_EQ(servo_pulse_for(sv, (2048L + 1024) << 16), 2000 * 16); /* clamped to pulse_max */
    CHECK_EQ(servo_pulse_for(sv, (2048L - 256) << 16), 1250 * 16);
    CHECK_EQ(sv->lo, 2048 - 512);
    CHECK_EQ(sv->hi, 2048 + 512);
    CHECK_EQ(write_result(1, 10, 1, 1), DXL_OK); /* reverse */
    CHECK_EQ(servo_pulse_for(sv, (2048L - 256) << 16), 1750 * 16);
    CHECK_EQ(write_result(1, 10, 0, 1), DXL_OK);
    CHECK_EQ(write_result(1, 20, 100, 4), DXL_OK); /* homing offset: Present = horn + 100 */
    CHECK_EQ(servo_pulse_for(sv, 2148L << 16), 1500 * 16);
    CHECK_EQ(sv->lo, 2148 - 512);

    /* never outside the calibrated pulse range, whatever the settings and the goal */
    uint32_t seed = 12345;
    for (int trial = 0; trial < 2000; trial++) {
        seed = seed * 1103515245u + 12345u;
        servo_t t;
        servo_init(&t, 0, NULL);
        t.s.pulse_min = (uint16_t)(500 + (seed >> 8) % 1500);
        t.s.pulse_max = (uint16_t)(t.s.pulse_min + (seed >> 4) % 500);
        if (t.s.pulse_max > 2500)
            t.s.pulse_max = 2500;
        t.s.pulse_center = (uint16_t)(500 + (seed >> 12) % 2001);
        t.s.pulse_per_90 = (uint16_t)(100 + (seed >> 3) % 1901);
        t.s.drive_mode = (uint8_t)(seed >> 30 & 1);
        t.s.homing_offset = (int32_t)((seed >> 5) % 20001) - 10000;
        servo_settings_changed(&t);
        int32_t pos = (int32_t)((seed >> 7) % 8192) - 2048;
        uint16_t p = servo_pulse_for(&t, pos * 65536);
        CHECK(p >= t.s.pulse_min * 16 && p <= t.s.pulse_max * 16);
        /* and every goal the limits let through maps inside without clamping */
        uint16_t plo = servo_pulse_for(&t, t.lo * 65536L), phi = servo_pulse_for(&t, t.hi * 65536L);
        CHECK(plo >= t.s.pulse_min * 16 && phi <= t.s.pulse_max * 16);
    }
}

static void test_speed_limit_and_estimate(void)
{
    fresh();
    servo_t *sv = &servos[0];
    CHECK_EQ(board.step_per_unit, 20491); /* 0.229 rpm × 20 ms in ticks << 16 */
    CHECK_EQ(write_result(1, 58, 0, 2), DXL_OK); /* no watchdog: this test is silent for seconds */
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(pwm[0], 1500 * 16); /* torque on: pulses at once, where the horn is thought to be */
    CHECK_EQ(write_result(1, 112, 100, 4), DXL_OK); /* 137 °/s */
    CHECK_EQ(write_result(1, 116, 2448, 4), DXL_OK);
    int32_t prev = sv->cmd;
    int frames = 0;
    while (sv->cmd != 2448L << 16 && frames < 1000) {
        run_frames(1);
        frames++;
        int32_t step = sv->cmd - prev;
        CHECK(step > 0 && step <= 100 * 20491);
        prev = sv->cmd;
    }
    CHECK_EQ(frames, (400L * 65536 + 100 * 20491 - 1) / (100 * 20491)); /* 13 periods for 400 ticks */
    CHECK(read_reg(1, 122, 1) == 1 || sv->est != sv->cmd); /* still settling: moving */
    CHECK(sv->est < sv->cmd);                               /* the estimate lags */
    CHECK_EQ(read_reg(1, 140, 4), 2448);                    /* Position Trajectory */
    run_frames(100);
    CHECK_EQ(read_reg(1, 132, 4), 2448); /* settled */
    CHECK_EQ(read_reg(1, 122, 1), 0);
    CHECK_EQ(read_reg(1, 86, 2), 1500 + 400 * 1000 / 1024 + 1); /* 1890.6 µs → 1891 */

    /* Profile Velocity above Velocity Limit (or 0) moves at the limit */
    CHECK_EQ(write_result(1, 112, 0, 4), DXL_OK);
    CHECK_EQ(write_result(1, 116, 2048, 4), DXL_OK);
    prev = sv->cmd;
    run_frames(1);
    CHECK_EQ(prev - sv->cmd, 437L * 20491);

    /* the first-order estimate: one period closes T / (τ + T) of the gap */
    fresh();
    sv = &servos[0];
    CHECK_EQ(sv->alpha, (20000ull << 16) / (30000 + 20000));
    CHECK_EQ(write_result(1, 60, 0, 2), DXL_OK); /* τ = 0: the estimate is the trajectory */
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(write_result(1, 116, 2100, 4), DXL_OK);
    run_frames(1);
    CHECK_EQ(sv->est, sv->cmd);
}

static void test_torque_off_and_watchdog(void)
{
    fresh();
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(write_result(1, 116, 2300, 4), DXL_OK);
    run_frames(10);
    CHECK(pwm[0] > 1500 * 16);
    CHECK_EQ(pwm[1], 0); /* channel 2: torque off, no pulses */
    CHECK_EQ(write_result(1, 64, 0, 1), DXL_OK);
    CHECK_EQ(pwm[0], 0);
    run_frames(5);
    CHECK_EQ(pwm[0], 0);

    /* neutral: after 1 s without a packet the goal becomes the neutral position */
    CHECK_EQ(write_result(1, 56, 1900, 2), DXL_OK);
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(read_reg(1, 116, 4), read_reg(1, 132, 4)); /* torque on holds the estimate */
    CHECK_EQ(write_result(1, 116, 2300, 4), DXL_OK);
    CHECK_EQ(write_result(2, 58, 0, 2), DXL_OK);  /* channel 2's watchdog off */
    CHECK_EQ(write_result(2, 64, 1, 1), DXL_OK);
    CHECK_EQ(write_result(2, 116, 2300, 4), DXL_OK);
    CHECK_EQ(write_result(3, 30, WATCHDOG_RELEASE, 1), DXL_OK);
    CHECK_EQ(write_result(3, 64, 1, 1), DXL_OK);
    run_frames(49); /* 980 ms */
    CHECK_EQ(servos[0].watchdog_tripped, 0);
    CHECK_EQ(read_reg(1, 116, 4), 2300); /* any packet counts: the host is alive */
    run_frames(50);                      /* 1000 ms since that read */
    CHECK_EQ(servos[0].watchdog_tripped, 0);
    run_frames(1);
    CHECK_EQ(servos[0].watchdog_tripped, 1);
    CHECK_EQ(servos[0].goal, 1900);
    CHECK_EQ(servos[1].goal, 2300);       /* watchdog off */
    CHECK_EQ(servos[2].torque, 0);        /* released */
    CHECK_EQ(pwm[2], 0);
    run_frames(100);
    CHECK_EQ(pwm[0], servo_pulse_for(&servos[0], 1900L << 16));
    CHECK_EQ(read_reg(1, 71, 1), 1);
    CHECK_EQ(write_result(1, 116, 2000, 4), DXL_OK); /* a new goal: the host is in charge again */
    CHECK_EQ(read_reg(1, 71, 1), 0);
}

/* A packet heard while a motion step is under way (the main loop takes the host's bytes between
 * channels) came after the step's clock read: it is not 49 days of silence. Before the fix the
 * watchdog tripped and sent the goal just applied to neutral (a timed frame lost on the Uno). */
static void test_watchdog_and_a_packet_during_a_step(void)
{
    fresh();
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(write_result(1, 116, 2300, 4), DXL_OK);
    run_frames(5);
    now_ms += FRAME_US / 1000;
    bridge_frames_begin(1);
    now_ms += 1;
    CHECK_EQ(read_reg(2, 116, 4), read_reg(2, 116, 4)); /* packets mid-step */
    while (bridge_frame_step()) {
    }
    CHECK_EQ(servos[0].watchdog_tripped, 0);
    CHECK_EQ(servos[0].goal, 2300);
}

static void test_output_fault(void)
{
    fresh();
    CHECK_EQ(write_result(4, 64, 1, 1), DXL_OK);
    fault[3] = 1;
    run_frames(1);
    CHECK_EQ(servos[3].torque, 0);
    CHECK_EQ(pwm[3], 0);
    status_t r[2];
    send(4, DXL_PING, NULL, 0);
    CHECK_EQ(replies(r, 2), 1);
    CHECK_EQ(r[0].error, DXL_ALERT);
    CHECK_EQ(read_reg(4, 70, 1), 0x10);
    CHECK_EQ(write_result(4, 64, 1, 1), DXL_ERR_RESULT_FAIL);
    fault[3] = 0;
    send(4, DXL_REBOOT, NULL, 0);
    CHECK_EQ(replies(r, 2), 1);
    run_frames(1);
    CHECK_EQ(read_reg(4, 70, 1), 0);
    CHECK_EQ(write_result(4, 64, 1, 1), DXL_OK);
}

/* --- settings ------------------------------------------------------------------------------ */

static void save_all(void)
{
    int guard = 0;
    while (bridge_idle() && guard++ < 100000) {
    }
}

/* --- timed frames -------------------------------------------------------------------------- */

static uint8_t applied_ch[64];
static uint16_t applied_goal[64];
static unsigned n_applied;

static void record(uint8_t channel, uint16_t goal)
{
    if (n_applied < 64) {
        applied_ch[n_applied] = channel;
        applied_goal[n_applied] = goal;
    }
    n_applied++;
}

/* The buffer on its own: play-time order, one frame per play time, the full and late rules, the
 * horizon, a channel forgotten, all across the clock's wrap (`base` is the committed period start). */
static void frames_rules(uint32_t base)
{
    const uint32_t P = FRAME_US;
    frames_init(base);
    n_applied = 0;
    /* out of order in, in order out; two goals of one play time make one frame */
    CHECK_EQ(frames_add(0, base + 3 * P, 300, base), FRAME_OK);
    CHECK_EQ(frames_add(0, base + 1 * P, 100, base), FRAME_OK);
    CHECK_EQ(frames_add(2, base + 2 * P, 220, base), FRAME_OK);
    CHECK_EQ(frames_add(1, base + 2 * P, 210, base), FRAME_OK);
    CHECK_EQ(frames.count, 3);
    CHECK_EQ(frames_take(base + P - 1, record), 0); /* not due yet: a µs early */
    CHECK_EQ(frames_take(base + P, record), 1);
    CHECK_EQ(n_applied, 1);
    CHECK_EQ(applied_goal[0], 100);
    CHECK_EQ(frames_take(base + 3 * P, record), 2); /* a step that missed a period takes both, in order */
    CHECK_EQ(n_applied, 4);
    CHECK_EQ(applied_ch[1], 1);
    CHECK_EQ(applied_goal[1], 210);
    CHECK_EQ(applied_ch[2], 2);
    CHECK_EQ(applied_goal[3], 300);
    CHECK_EQ(frames.count, 0);
    CHECK_EQ(frames.late + frames.dropped, 0);

    /* late: not after the committed period start; taken, counted once a frame, applied next */
    uint32_t c = base + 3 * P;
    CHECK_EQ(frames_add(4, c, 444, c + 100), FRAME_LATE);
    CHECK_EQ(frames_add(5, c, 555, c + 100), FRAME_LATE);
    CHECK_EQ(frames_add(4, c - 7 * P, 404, c + 100), FRAME_LATE);
    CHECK_EQ(frames.late, 2);
    CHECK_EQ(frames_add(4, c + 1, 414, c + 100), FRAME_OK); /* a µs after it: on time */
    n_applied = 0;
    CHECK_EQ(frames_take(c + P, record), 3);
    CHECK_EQ(n_applied, 4);
    CHECK_EQ(applied_goal[0], 404); /* the oldest first, so the newest goal wins */
    CHECK_EQ(applied_goal[3], 414);

    /* full: a new play time is refused, counted once however many goals it carries; the buffered
     * frames stay and still take goals */
    c += P;
    for (unsigned k = 1; k <= FRAMES_MAX; k++)
        CHECK_EQ(frames_add(0, c + k * P, (uint16_t)k, c), FRAME_OK);
    CHECK_EQ(frames_add(0, c + 20 * P, 9, c), FRAME_FULL);
    CHECK_EQ(frames_add(1, c + 20 * P, 9, c), FRAME_FULL);
    CHECK_EQ(frames_add(0, c + P / 2, 9, c), FRAME_FULL); /* earlier than all: still refused */
    CHECK_EQ(frames.dropped, 2);
    CHECK_EQ(frames_add(3, c + 2 * P, 33, c), FRAME_OK);
    CHECK_EQ(frames.count, FRAMES_MAX);
    /* the horizon: 5 s ahead is taken (once there is room), further is a clock mistake */
    CHECK_EQ(frames_add(0, c + FRAMES_HORIZON_US + 1, 9, c), FRAME_TOO_FAR);
    CHECK_EQ(frames.dropped, 3);

    /* forgetting a channel: a frame left with no goal goes; the others keep theirs */
    frames_forget(0);
    CHECK_EQ(frames.count, 1);
    n_applied = 0;
    CHECK_EQ(frames_take(c + 20 * P, record), 1);
    CHECK_EQ(n_applied, 1);
    CHECK_EQ(applied_ch[0], 3);
    CHECK_EQ(applied_goal[0], 33);
    CHECK_EQ(frames_add(0, c + 21 * P + FRAMES_HORIZON_US - 1, 9, c + 21 * P), FRAME_OK);
    frames_clear();
    CHECK_EQ(frames.count, 0);
    for (unsigned k = 1; k <= FRAMES_MAX; k++) /* every slot free again */
        CHECK_EQ(frames_add(1, c + 30 * P + k, 1, c + 30 * P), FRAME_OK);
}

static void timed_write(uint8_t id, uint32_t play_us, int32_t goal)
{
    uint8_t q[10] = {REG_TIMED_GOAL, 0};
    for (unsigned k = 0; k < 4; k++) {
        q[2 + k] = (uint8_t)(play_us >> (8 * k));
        q[6 + k] = (uint8_t)((uint32_t)goal >> (8 * k));
    }
    send(id, DXL_WRITE, q, sizeof q);
}

static uint8_t timed_result(uint8_t id, uint32_t play_us, int32_t goal)
{
    status_t r[2];
    timed_write(id, play_us, goal);
    int n = replies(r, 2);
    CHECK_EQ(n, 1);
    return n == 1 ? (uint8_t)(r[0].error & 0x7F) : 0xFF;
}

/* Through the protocol: the registers, the goals applied at the motion step for their period and
 * not before, a SYNC WRITE as one frame, the errors, REBOOT, clearing; `base`: the clock at 0 ms. */
static void frames_through_the_bridge(uint32_t base)
{
    clock_base = base;
    fresh();
    CHECK_EQ((uint32_t)read_reg(1, REG_BOARD_CLOCK, 4), base);
    now_ms = 47;
    clock_extra_us = 123;
    CHECK_EQ((uint32_t)read_reg(3, REG_BOARD_CLOCK, 4), base + 47123u); /* every channel shows the board's */
    CHECK_EQ((uint32_t)read_reg(1, 160, 4), base + 40000u);             /* the period under way began */
    CHECK_EQ(read_reg(1, 164, 2), FRAME_US);
    CHECK_EQ(read_reg(1, 166, 1), FRAMES_MAX);
    now_ms = 40;
    clock_extra_us = 0;
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(write_result(2, 64, 1, 1), DXL_OK);
    run_frames(1); /* 60 ms: the step for the period at 80 ms */

    /* ID 1 at 120 ms, IDs 1 and 2 at 100 ms in one SYNC WRITE: out of order, one frame each */
    CHECK_EQ(timed_result(1, base + 120000u, 2100), DXL_OK);
    uint8_t sw[4 + 2 * 9] = {REG_TIMED_GOAL, 0, 8, 0};
    const uint32_t at = base + 100000u;
    const int32_t g[2] = {2010, 2020};
    for (unsigned i = 0; i < 2; i++) {
        sw[4 + 9 * i] = (uint8_t)(i + 1);
        for (unsigned k = 0; k < 4; k++) {
            sw[5 + 9 * i + k] = (uint8_t)(at >> (8 * k));
            sw[9 + 9 * i + k] = (uint8_t)((uint32_t)g[i] >> (8 * k));
        }
    }
    send(DXL_BROADCAST, DXL_SYNC_WRITE, sw, sizeof sw);
    CHECK_EQ(n_tx, 0);
    CHECK_EQ(read_reg(1, 167, 1), 2);
    CHECK_EQ(read_reg(1, 148, 4), 0); /* the timed pair is the buffer's: it reads 0 */
    uint16_t before = pwm[0];
    run_frames(1); /* 80 ms: the step for 100 ms */
    CHECK_EQ(read_reg(1, REG_GOAL_POSITION, 4), 2010);
    CHECK_EQ(read_reg(2, REG_GOAL_POSITION, 4), 2020);
    CHECK(pwm[0] != before);
    CHECK_EQ(pwm[0], servo_pulse_for(&servos[0], 2010L << 16)); /* within a period's speed limit */
    CHECK_EQ(read_reg(1, 167, 1), 1);
    run_frames(1); /* 100 ms: the step for 120 ms */
    CHECK_EQ(read_reg(1, REG_GOAL_POSITION, 4), 2100);
    CHECK_EQ(read_reg(2, REG_GOAL_POSITION, 4), 2020);
    CHECK_EQ(read_reg(1, 167, 1), 0);

    /* late: the step for 120 ms is done, so 120 ms is late: taken (status OK), applied at the next
     * step, counted */
    CHECK_EQ(timed_result(1, base + 120000u, 2111), DXL_OK);
    CHECK_EQ(read_reg(1, 168, 2), 1);
    run_frames(1);
    CHECK_EQ(read_reg(1, REG_GOAL_POSITION, 4), 2111);

    /* errors: a goal past the limit, a play time past the horizon, a full buffer, half the pair */
    CHECK_EQ(write_result(1, 64, 0, 1), DXL_OK);
    CHECK_EQ(write_result(1, 48, 3000, 4), DXL_OK);
    CHECK_EQ(write_result(1, 64, 1, 1), DXL_OK);
    CHECK_EQ(timed_result(1, base + 200000u, 3001), DXL_ERR_DATA_LIMIT);
    CHECK_EQ(timed_result(1, base + 200000u + FRAMES_HORIZON_US, 2000), DXL_ERR_DATA_RANGE);
    for (unsigned k = 0; k < FRAMES_MAX; k++)
        CHECK_EQ(timed_result(2, base + 200000u + k * FRAME_US, 2000 + (int32_t)k), DXL_OK);
    CHECK_EQ(timed_result(1, base + 200000u + FRAMES_MAX * FRAME_US, 2000), DXL_ERR_RESULT_FAIL);
    CHECK_EQ(read_reg(1, 170, 2), 2);
    CHECK_EQ(write_result(1, REG_TIMED_GOAL, 5, 4), DXL_ERR_ACCESS); /* the play time alone */
    CHECK_EQ(write_result(1, 168, 0, 2), DXL_ERR_ACCESS);            /* the counters are read-only */
    CHECK_EQ(write_result(1, 167, 1, 1), DXL_ERR_DATA_RANGE);        /* only 0 empties the buffer */
    CHECK_EQ(read_reg(1, 167, 1), FRAMES_MAX);

    /* REBOOT of a channel forgets its goals; writing 0 to frames_queued empties the buffer */
    CHECK_EQ(timed_result(1, base + 200000u, 2048), DXL_OK);
    send(2, DXL_REBOOT, NULL, 0);
    replies(NULL, 0);
    CHECK_EQ(read_reg(1, 167, 1), 1);
    CHECK_EQ(write_result(3, 167, 0, 1), DXL_OK);
    CHECK_EQ(read_reg(1, 167, 1), 0);
    int32_t held = read_reg(1, REG_GOAL_POSITION, 4); /* torque-on made it the estimate's */
    CHECK(held != 2048);
    run_frames(10);
    CHECK_EQ(read_reg(1, REG_GOAL_POSITION, 4), held); /* the 2048 at 200 ms is gone */
    clock_base = 0;
}

/* --- standalone shows ----------------------------------------------------------------------- */

static void put_le(uint8_t *p, uint32_t v, unsigned n)
{
    for (unsigned k = 0; k < n; k++)
        p[k] = (uint8_t)(v >> (8 * k));
}

/* A show of `rows` rows for IDs 1 and `id2` (channels 0 and 2 by default; goals 2000 + 10 k and
 * 2100 - 10 k), sound 20 ms in. */
static void write_show(uint32_t rows, uint8_t flags, uint8_t id2)
{
    memset(show_area, 0xFF, sizeof show_area);
    memcpy(show_area, "AFS1", 4);
    show_area[4] = 2;
    show_area[5] = flags;
    put_le(show_area + 6, 0, 2);
    put_le(show_area + 8, FRAME_US, 4);
    put_le(show_area + 12, rows, 4);
    put_le(show_area + 16, 20000, 4);
    show_area[20] = 1;
    show_area[21] = id2;
    uint32_t at = 22;
    for (uint32_t k = 0; k < rows; k++, at += 4) {
        put_le(show_area + at, 2000 + 10 * k, 2);
        put_le(show_area + at + 2, 2100 - 10 * k, 2);
    }
    put_le(show_area + at, dxl_crc(0, show_area, (uint16_t)at), 2);
    show_size = sizeof show_area;
}

/* Steps until the trigger, read in two steps in a row, starts the show. */
static void press(void)
{
    trigger_pin = 1;
    run_frames(2);
    trigger_pin = 0;
}

static void test_standalone_show(void)
{
    fresh(); /* no show area at all */
    CHECK_EQ(read_reg(1, 172, 1), SHOW_NONE);
    press();
    CHECK_EQ(servos[0].torque, 0);

    write_show(5, 0, 3);
    fresh();
    show_size = sizeof show_area; /* (fresh forgets it: load again) */
    CHECK_EQ(show_load(), SHOW_READY);
    CHECK_EQ(read_reg(1, 172, 1), SHOW_READY);
    CHECK_EQ(read_reg(3, 174, 4), 5);
    trigger_pin = 1; /* held since power-on: not a press until released */
    run_frames(5);
    CHECK_EQ(show_state(), SHOW_READY);
    trigger_pin = 0;
    run_frames(1);
    trigger_pin = 1;
    run_frames(1);
    CHECK_EQ(show_state(), SHOW_READY); /* one step of contact: a bounce */
    run_frames(1);
    trigger_pin = 0;
    CHECK_EQ(show_state(), SHOW_LEAD_IN);
    CHECK_EQ(servos[0].torque, 1);
    CHECK_EQ(servos[2].torque, 1);
    CHECK_EQ(servos[1].torque, 0); /* not in the show */
    CHECK_EQ(servos[0].goal, 2000);
    CHECK_EQ(servos[2].goal, 2100);
    run_frames(49); /* the lead-in: 1 s, row 0 held; no packet from a host all along */
    CHECK_EQ(show_state(), SHOW_LEAD_IN);
    run_frames(1);
    CHECK_EQ(show_state(), SHOW_PLAYING);
    CHECK_EQ(cue_pin, 0);
    run_frames(1);
    CHECK_EQ(servos[0].goal, 2010);
    CHECK_EQ(servos[2].goal, 2090);
    CHECK_EQ(cue_pin, 0);
    run_frames(1); /* the step nearest the sound (20 ms after row 0; this fake HAL steps at the period's
                    * start, a period before the pulses) */
    CHECK_EQ(cue_pin, 1);
    run_frames(2);
    CHECK_EQ(servos[0].goal, 2040);
    CHECK_EQ(servos[0].watchdog_tripped, 0);
    run_frames(1); /* past the last row: to neutral, cue off */
    CHECK_EQ(show_state(), SHOW_ENDING);
    CHECK_EQ(cue_pin, 0);
    CHECK_EQ(servos[0].goal, servos[0].s.neutral);
    run_frames(50); /* 1 s later: torque off */
    CHECK_EQ(show_state(), SHOW_READY);
    CHECK_EQ(servos[0].torque, 0);
    CHECK_EQ(servos[2].torque, 0);
    CHECK_EQ(pwm[0], 0);

    /* pressed again while it plays: it ends now */
    press();
    CHECK_EQ(show_state(), SHOW_LEAD_IN);
    run_frames(3);
    press();
    CHECK_EQ(show_state(), SHOW_ENDING);
    CHECK_EQ(servos[2].goal, servos[2].s.neutral);
    run_frames(51);
    CHECK_EQ(show_state(), SHOW_READY);
    CHECK_EQ(servos[2].torque, 0);

    /* loop: row 0 again after the last, the cue low for one step between the passes */
    write_show(3, 1, 3);
    fresh();
    show_size = sizeof show_area;
    show_load();
    run_frames(1);
    press();
    run_frames(50 + 2); /* rows 0, 1, 2: the cue is on from row 2's step */
    CHECK_EQ(cue_pin, 1);
    CHECK_EQ(servos[0].goal, 2020);
    run_frames(1);
    CHECK_EQ(show_state(), SHOW_PLAYING);
    CHECK_EQ(servos[0].goal, 2000);
    CHECK_EQ(cue_pin, 0);
    run_frames(2);
    CHECK_EQ(cue_pin, 1);

    /* refused, the trigger then does nothing: a damaged CRC, an ID no channel has, too big */
    write_show(5, 0, 3);
    show_area[25] ^= 1;
    fresh();
    show_size = sizeof show_area;
    CHECK_EQ(show_load(), SHOW_NONE);
    run_frames(1);
    press();
    CHECK_EQ(servos[0].torque, 0);
    write_show(5, 0, 99); /* no channel answers as 99 */
    CHECK_EQ(show_load(), SHOW_NONE);
    write_show(5, 0, 3);
    show_size = 30;
    CHECK_EQ(show_load(), SHOW_NONE);
    show_size = 24; /* the header and less room than the IDs need */
    CHECK_EQ(show_load(), SHOW_NONE);
    CHECK_EQ(read_reg(1, 174, 4), 0);

    /* a goal outside a channel's limits is not taken (as a WRITE of it would not be) */
    write_show(5, 0, 3);
    fresh();
    show_size = sizeof show_area;
    CHECK_EQ(write_result(1, 52, 2005, 4), DXL_OK); /* channel 0: min position 2005 */
    show_load();
    run_frames(1);
    press();
    CHECK(servos[0].goal != 2000);
    CHECK_EQ(servos[0].goal, read_reg(1, 132, 4)); /* where torque on held it */
    CHECK_EQ(servos[2].goal, 2100);
}

static void test_timed_frames(void)
{
    frames_rules(0);
    frames_rules(0xFFFFFFFFu - 2 * FRAME_US - 5); /* the clock wraps between the frames */
    frames_rules(0x7FFFFFF0u);                     /* and where a signed clock would */
    frames_through_the_bridge(0);
    frames_through_the_bridge(0xFFFFFFFFu - 90000u); /* wraps between 80 and 100 ms */
}

static void test_persistence(void)
{
    fresh();
    save_all();
    CHECK_EQ(write_result(1, 14, 900, 2), DXL_OK);
    CHECK_EQ(write_result(2, REG_ID, 30, 1), DXL_OK);
    CHECK_EQ(write_result(3, 58, 250, 2), DXL_OK);
    CHECK_EQ(write_result(3, 64, 1, 1), DXL_OK);  /* RAM: not saved */
    CHECK_EQ(write_result(3, 112, 77, 4), DXL_OK);
    CHECK_EQ(write_result(4, REG_BAUD_RATE, 4, 1), DXL_OK);
    save_all();
    bridge_init(); /* power cycle */
    CHECK_EQ(baud_set, 4);
    CHECK_EQ(read_reg(1, 14, 2), 900);
    CHECK_EQ(read_reg(30, 62, 1), 1);
    CHECK_EQ(read_reg(3, 58, 2), 250);
    CHECK_EQ(read_reg(3, 64, 1), 0);
    CHECK_EQ(read_reg(3, 112, 4), 0);
    /* a damaged record: that channel alone returns to its defaults */
    ee[EE_RECORD(0) + 3] ^= 0x40;
    bridge_init();
    CHECK_EQ(read_reg(1, 14, 2), 1000);
    CHECK_EQ(read_reg(30, 62, 1), 1);
    /* FACTORY RESET 0x02 keeps ID and baud, 0xFF resets them */
    const uint8_t keep[] = {0x02};
    status_t r[2];
    send(30, DXL_FACTORY_RESET, keep, 1);
    CHECK_EQ(replies(r, 2), 1);
    CHECK_EQ(read_reg(30, 62, 1), 1);
    const uint8_t all[] = {0xFF};
    send(3, DXL_FACTORY_RESET, all, 1);
    CHECK_EQ(replies(r, 2), 1);
    CHECK_EQ(read_reg(3, 58, 2), 1000);
    CHECK_EQ(baud_set, DEFAULT_BAUD);
    send(30, DXL_FACTORY_RESET, all, 1);
    CHECK_EQ(replies(r, 2), 1);
    CHECK_EQ(read_reg(2, 62, 1), 1); /* back to ID 2 */
}

/* --- command-line helpers for pytest ------------------------------------------------------- */

static unsigned parse_hex(const char *s, uint8_t *out, unsigned max)
{
    unsigned n = 0;
    while (s[0] && s[1] && n < max) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1)
            break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void print_byte(uint8_t b) { printf("%02x", b); }

int main(int argc, char **argv)
{
    if (argc >= 2 && strcmp(argv[1], "crc") == 0) {
        for (int i = 2; i < argc; i++) {
            uint8_t buf[1024];
            unsigned n = parse_hex(argv[i], buf, sizeof buf);
            printf("%u\n", dxl_crc(0, buf, (uint16_t)n));
        }
        return 0;
    }
    if (argc == 4 && strcmp(argv[1], "status") == 0) {
        uint8_t buf[200];
        unsigned n = parse_hex(argv[3], buf, sizeof buf);
        dxl_send_status(print_byte, (uint8_t)atoi(argv[2]), 0, buf, (uint16_t)n);
        printf("\n");
        return 0;
    }
    test_crc();
    test_parser();
    test_status_writer();
    test_ping_and_broadcast();
    test_status_return_level();
    test_table_rules();
    test_sync_read_write();
    test_return_delay_and_baud();
    test_pulse_mapping();
    test_speed_limit_and_estimate();
    test_torque_off_and_watchdog();
    test_watchdog_and_a_packet_during_a_step();
    test_output_fault();
    test_persistence();
    test_timed_frames();
    test_standalone_show();
    printf("core: %d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
