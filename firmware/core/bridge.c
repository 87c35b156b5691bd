/* Protocol 2.0 instructions on the board's channels (see bridge.h): who answers, in what order,
 * with which error byte, and the broadcast rules; settings saved to EEPROM in the background. */
#include "bridge.h"

#include <string.h>

#include "dxl.h"
#include "frames.h"
#include "hal.h"
#include "show.h"

servo_t servos[BRIDGE_MAX_CHANNELS];
uint8_t n_servos;

#ifndef REPLY_MAX
#define REPLY_MAX SERVO_TABLE_SIZE /* the longest READ answered (the ATmega328P's RAM asks for less) */
#endif

static dxl_parser_t parser;
static uint8_t reply[REPLY_MAX];
static uint32_t heard_ms;     /* when the last valid packet arrived: the watchdog's reference */
static uint8_t board_dirty;   /* the board block (baud) needs saving */

servo_t *bridge_servo(uint8_t id)
{
    for (uint8_t i = 0; i < n_servos; i++)
        if (servos[i].s.id == id)
            return &servos[i];
    return NULL;
}

static uint8_t id_taken(uint8_t id, const servo_t *self)
{
    servo_t *other = bridge_servo(id);
    return other != NULL && other != self;
}

/* --- settings in EEPROM ------------------------------------------------------------------- */

static uint16_t record_crc(uint8_t ch, const servo_settings_t *s)
{
    return dxl_crc((uint16_t)(EE_LAYOUT << 8 | ch), (const uint8_t *)s, sizeof *s);
}

/* The board block as it should be in EEPROM. */
static void board_image(uint8_t *out)
{
    out[0] = EE_MAGIC0;
    out[1] = EE_MAGIC1;
    out[2] = EE_LAYOUT;
    out[3] = board.baud;
    uint16_t crc = dxl_crc(0, out, 4);
    out[4] = (uint8_t)(crc & 0xFF);
    out[5] = (uint8_t)(crc >> 8);
}

/* Write the first byte of `want` that EEPROM at `address` does not hold yet; 0 when it holds all. */
static uint8_t save_step(uint16_t address, const uint8_t *want, uint16_t n, const uint8_t *tail, uint8_t n_tail)
{
    for (uint16_t i = 0; i < n + n_tail; i++) { /* data before CRC: a cut write fails the CRC */
        uint8_t b = i < n ? want[i] : tail[i - n];
        if (hal_ee_read((uint16_t)(address + i)) != b) {
            hal_ee_write((uint16_t)(address + i), b);
            return 1;
        }
    }
    return 0;
}

static void load(void)
{
    uint8_t head[EE_BOARD_SIZE];
    for (uint8_t i = 0; i < EE_BOARD_SIZE; i++)
        head[i] = hal_ee_read(i);
    uint8_t board_ok = head[0] == EE_MAGIC0 && head[1] == EE_MAGIC1 && head[2] == EE_LAYOUT &&
                       dxl_crc(0, head, 4) == (uint16_t)(head[4] | head[5] << 8) && head[3] <= 4;
    board.baud = board_ok ? head[3] : DEFAULT_BAUD;
    board_dirty = !board_ok;
    for (uint8_t ch = 0; ch < n_servos; ch++) {
        servo_settings_t s;
        uint8_t *b = (uint8_t *)&s;
        for (uint16_t i = 0; i < sizeof s; i++)
            b[i] = hal_ee_read((uint16_t)(EE_RECORD(ch) + i));
        uint16_t stored = (uint16_t)(hal_ee_read((uint16_t)(EE_RECORD(ch) + sizeof s)) |
                                     hal_ee_read((uint16_t)(EE_RECORD(ch) + sizeof s + 1)) << 8);
        uint8_t ok = board_ok && stored == record_crc(ch, &s);
        servo_init(&servos[ch], ch, ok ? &s : NULL);
        servos[ch].settings_dirty = !ok;
    }
}

uint8_t bridge_idle(void)
{
    if (!hal_ee_ready())
        return 1;
    if (board_dirty) {
        uint8_t image[EE_BOARD_SIZE];
        board_image(image);
        if (save_step(0, image, EE_BOARD_SIZE, NULL, 0))
            return 1;
        board_dirty = 0;
    }
    for (uint8_t ch = 0; ch < n_servos; ch++) {
        if (!servos[ch].settings_dirty)
            continue;
        const servo_settings_t *s = &servos[ch].s;
        uint16_t crc = record_crc(ch, s);
        uint8_t tail[2] = {(uint8_t)(crc & 0xFF), (uint8_t)(crc >> 8)};
        if (save_step(EE_RECORD(ch), (const uint8_t *)s, sizeof *s, tail, 2))
            return 1;
        servos[ch].settings_dirty = 0;
    }
    return 0;
}

/* --- outputs ------------------------------------------------------------------------------ */

static void outputs(void)
{
    for (uint8_t i = 0; i < n_servos; i++)
        hal_pwm(servos[i].channel, servos[i].torque ? servos[i].pulse : 0);
}

static uint8_t frames_due, frame_next; /* the motion step under way: its periods, the next channel */
static uint32_t frame_ms;

uint8_t bridge_frame_step(void)
{
    if (!frames_due)
        return 0;
    servo_t *sv = &servos[frame_next];
    if (hal_output_fault(sv->channel) && !sv->hardware_error) {
        sv->hardware_error = 0x10; /* bit 4 (electrical shock): the output stage is not there */
        sv->torque = 0;            /* as an X servo's Shutdown does: only a reboot clears it */
        sv->pulse = 0;
    }
    servo_step(sv, frames_due, frame_ms, heard_ms);
    hal_pwm(sv->channel, sv->torque ? sv->pulse : 0);
    if (++frame_next == n_servos)
        frames_due = 0;
    return 1;
}

/* A timed frame's goal, at the motion step for its pulses: checked again as a written goal is (the
 * limits may have changed since it was buffered, with torque off). */
static void apply_timed(uint8_t channel, uint16_t goal)
{
    if (channel < n_servos)
        servo_set_goal(&servos[channel], goal);
}

void bridge_frames_begin(uint8_t n)
{
    if (!n)
        return;
    while (bridge_frame_step()) { /* the step before is finished first (it takes well under a period) */
    }
    uint32_t now_us, start_us; /* this step's widths go out at the next period start */
    hal_clock(&now_us, &start_us);
    if (show_take(now_us, start_us + board.frame_us))
        heard_ms = hal_ms(); /* a standalone show is the host while it runs: no watchdog */
    frames_take(start_us + board.frame_us, apply_timed);
    frames_due = n;
    frame_next = 0;
    frame_ms = hal_ms();
    if (!n_servos)
        frames_due = 0;
}

void bridge_frames(uint8_t n)
{
    bridge_frames_begin(n);
    while (bridge_frame_step()) {
    }
}

void bridge_init(void)
{
    n_servos = hal_channel_count();
    if (n_servos > BRIDGE_MAX_CHANNELS)
        n_servos = BRIDGE_MAX_CHANNELS;
    servo_board_init(hal_frame_us());
    servo_id_taken = id_taken;
    dxl_parser_init(&parser);
    load();
    uint32_t now_us, start_us;
    hal_clock(&now_us, &start_us);
    frames_init(start_us); /* the period under way has its pulses */
    show_load();
    hal_set_baud(board.baud);
    heard_ms = hal_ms();
    outputs();
}

/* --- instructions ------------------------------------------------------------------------- */

static void status(servo_t *sv, uint8_t result, const uint8_t *params, uint16_t n)
{
    hal_service();
    if (sv->s.return_delay) {
        hal_flush();
        hal_delay_2us(sv->s.return_delay);
    }
    dxl_send_status(hal_put, sv->s.id, (uint8_t)(result | (sv->hardware_error ? DXL_ALERT : 0)), params, n);
}

static void ping(servo_t *sv)
{
    uint8_t p[3] = {(uint8_t)(SERVO_MODEL_NUMBER & 0xFF), (uint8_t)(SERVO_MODEL_NUMBER >> 8),
                    SERVO_FIRMWARE_VERSION};
    status(sv, DXL_OK, p, 3);
}

static void read_reply(servo_t *sv, uint16_t address, uint16_t length)
{
    if (sv->status_return_level < 1)
        return;
    uint8_t result = length > sizeof reply ? DXL_ERR_ACCESS : servo_read(sv, address, length, reply);
    status(sv, result, reply, result == DXL_OK ? length : 0);
}

/* REBOOT: the channel's RAM area, its buffered timed goals included, back to power-on values. */
static void reboot(servo_t *sv)
{
    servo_reboot(sv);
    frames_forget(sv->channel);
}

/* FACTORY RESET: 0xFF everything, 0x01 all but ID, 0x02 all but ID and baud rate. */
static void factory_reset(servo_t *sv, uint8_t what)
{
    uint8_t id = sv->s.id;
    servo_defaults(&sv->s, sv->channel);
    if (what != 0xFF || id_taken(sv->s.id, sv))
        sv->s.id = id; /* 0x01, 0x02 keep the ID; so does 0xFF if another channel has the default */
    if (what != 0x02 && board.baud != DEFAULT_BAUD) {
        board.baud = DEFAULT_BAUD;
        board.baud_dirty = 1;
    }
    servo_settings_changed(sv);
    reboot(sv);
    sv->settings_dirty = 1;
}

static uint16_t u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | p[1] << 8);
}

static void unicast(servo_t *sv, const dxl_parser_t *p)
{
    const uint8_t *q = p->params;
    uint16_t n = p->n_params;
    uint8_t answer = sv->status_return_level >= 2; /* decided before a write can change it */
    uint8_t result;
    if (!p->crc_ok) {
        if (answer)
            status(sv, DXL_ERR_CRC, NULL, 0);
        return;
    }
    switch (p->instruction) {
    case DXL_PING:
        ping(sv);
        return;
    case DXL_READ:
        if (n != 4) {
            if (sv->status_return_level >= 1)
                status(sv, DXL_ERR_DATA_LENGTH, NULL, 0);
            return;
        }
        read_reply(sv, u16(q), u16(q + 2));
        return;
    case DXL_WRITE:
        result = n < 3 ? DXL_ERR_DATA_LENGTH : servo_write(sv, u16(q), q + 2, (uint16_t)(n - 2));
        break;
    case DXL_REBOOT:
        if (answer)
            status(sv, DXL_OK, NULL, 0);
        reboot(sv);
        return;
    case DXL_FACTORY_RESET:
        result = n != 1 ? DXL_ERR_DATA_LENGTH : DXL_OK;
        if (result == DXL_OK && q[0] != 0xFF && q[0] != 0x01 && q[0] != 0x02)
            result = DXL_ERR_DATA_RANGE;
        if (answer)
            status(sv, result, NULL, 0);
        if (result == DXL_OK)
            factory_reset(sv, q[0]);
        return;
    default: /* REG WRITE, ACTION, CLEAR and the rest: not implemented */
        result = DXL_ERR_INSTRUCTION;
        break;
    }
    if (answer)
        status(sv, result, NULL, 0);
}

static void broadcast(const dxl_parser_t *p)
{
    const uint8_t *q = p->params;
    uint16_t n = p->n_params;
    if (!p->crc_ok)
        return;
    switch (p->instruction) {
    case DXL_PING: { /* every channel answers, in ID order */
        int16_t last = -1;
        for (;;) {
            servo_t *next = NULL;
            for (uint8_t i = 0; i < n_servos; i++)
                if (servos[i].s.id > last && (next == NULL || servos[i].s.id < next->s.id))
                    next = &servos[i];
            if (next == NULL)
                break;
            ping(next);
            last = next->s.id;
        }
        return;
    }
    case DXL_WRITE:
        if (n >= 3)
            for (uint8_t i = 0; i < n_servos; i++)
                servo_write(&servos[i], u16(q), q + 2, (uint16_t)(n - 2));
        return;
    case DXL_SYNC_WRITE: {
        if (n < 4)
            return;
        uint16_t address = u16(q), length = u16(q + 2);
        for (uint16_t i = 4; i + 1u + length <= n; i = (uint16_t)(i + 1 + length)) {
            servo_t *sv = bridge_servo(q[i]);
            if (sv != NULL)
                servo_write(sv, address, q + i + 1, length);
        }
        return;
    }
    case DXL_SYNC_READ: {
        if (n < 4)
            return;
        uint16_t address = u16(q), length = u16(q + 2);
        for (uint16_t i = 4; i < n; i++) { /* in the order the host listed them */
            servo_t *sv = bridge_servo(q[i]);
            if (sv != NULL)
                read_reply(sv, address, length);
        }
        return;
    }
    case DXL_REBOOT:
        for (uint8_t i = 0; i < n_servos; i++)
            reboot(&servos[i]);
        return;
    case DXL_FACTORY_RESET: /* broadcast 0xFF would give every channel the same ID: refused */
        if (n == 1 && (q[0] == 0x01 || q[0] == 0x02))
            for (uint8_t i = 0; i < n_servos; i++)
                factory_reset(&servos[i], q[0]);
        return;
    default: /* BULK and FAST SYNC instructions, ACTION: not implemented, no answer */
        return;
    }
}

void bridge_byte(uint8_t byte)
{
    if (!dxl_parse(&parser, byte))
        return;
    if (parser.crc_ok)
        heard_ms = hal_ms();
    if (parser.id == DXL_BROADCAST)
        broadcast(&parser);
    else {
        servo_t *sv = bridge_servo(parser.id);
        if (sv != NULL)
            unicast(sv, &parser);
    }
    if (board.baud_dirty) { /* the status went out at the old rate; now switch */
        hal_flush();
        hal_set_baud(board.baud);
        board.baud_dirty = 0;
        board_dirty = 1;
    }
    outputs();
}
