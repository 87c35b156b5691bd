/* Dynamixel Protocol 2.0 framing (see dxl.h): the part of the firmware that must agree byte for
 * byte with dynamixel_sdk, so it has no knowledge of registers or hardware. */
#include "dxl.h"

#include <stddef.h>

#include "hal.h"

/* CRC-16/0x8005 a byte at a time (four bits at a time cost the AVR a hundred cycles a byte): a
 * 256-entry table the compiler computes, so no table of magic numbers has to be trusted. The CRC
 * is linear, so the entry of a byte is the XOR of the entries of its bits; those eight are the
 * byte's bit shifted through eight steps of the polynomial. */
#define CRC_STEP(c) ((uint16_t)(((c) & 0x8000u) ? (((c) << 1) ^ 0x8005u) : ((c) << 1)))
#define CRC_STEP2(c) CRC_STEP(CRC_STEP(c))
#define CRC_BIT(i) CRC_STEP2(CRC_STEP2(CRC_STEP2(CRC_STEP2((uint16_t)(0x100u << (i))))))
enum { K0 = CRC_BIT(0), K1 = CRC_BIT(1), K2 = CRC_BIT(2), K3 = CRC_BIT(3),
       K4 = CRC_BIT(4), K5 = CRC_BIT(5), K6 = CRC_BIT(6), K7 = CRC_BIT(7) };
#define CRC_OF(b) ((uint16_t)(((b) & 1 ? K0 : 0) ^ ((b) & 2 ? K1 : 0) ^ ((b) & 4 ? K2 : 0) ^ ((b) & 8 ? K3 : 0) ^ \
                              ((b) & 16 ? K4 : 0) ^ ((b) & 32 ? K5 : 0) ^ ((b) & 64 ? K6 : 0) ^ ((b) & 128 ? K7 : 0)))
#define CRC_OF4(b) CRC_OF(b), CRC_OF((b) + 1), CRC_OF((b) + 2), CRC_OF((b) + 3)
#define CRC_OF16(b) CRC_OF4(b), CRC_OF4((b) + 4), CRC_OF4((b) + 8), CRC_OF4((b) + 12)
#define CRC_OF64(b) CRC_OF16(b), CRC_OF16((b) + 16), CRC_OF16((b) + 32), CRC_OF16((b) + 48)
static const uint16_t crc_table[256] FLASH = {CRC_OF64(0), CRC_OF64(64), CRC_OF64(128), CRC_OF64(192)};

/* inlined where bytes stream through (parser, status packets): a call per byte costs as much as the step */
static inline uint16_t crc_byte(uint16_t crc, uint8_t byte)
{
    return (uint16_t)(crc << 8) ^ flash_word(&crc_table[(uint8_t)(crc >> 8) ^ byte]);
}

uint16_t dxl_crc_update(uint16_t crc, uint8_t byte)
{
    return crc_byte(crc, byte);
}

uint16_t dxl_crc(uint16_t crc, const uint8_t *data, uint16_t n)
{
    while (n--)
        crc = crc_byte(crc, *data++);
    return crc;
}

enum { S_H1, S_H2, S_H3, S_RSV, S_ID, S_LEN_L, S_LEN_H, S_BODY };

static const uint8_t header[4] = {0xFF, 0xFF, 0xFD, 0x00};

void dxl_parser_init(dxl_parser_t *p)
{
    p->state = S_H1;
}

/* Remove stuffing in place: an FD that follows FF FF FD in the received bytes is dropped.
 * The pattern is matched on the received (stuffed) bytes, kept in p1..p3 since `b` is rewritten. */
static uint16_t unstuff(uint8_t *b, uint16_t n)
{
    uint16_t out = 0;
    uint8_t p1 = 0, p2 = 0, p3 = 0;
    for (uint16_t i = 0; i < n; i++) {
        uint8_t c = b[i];
        int stuffing = c == 0xFD && p1 == 0xFD && p2 == 0xFF && p3 == 0xFF;
        p3 = p2;
        p2 = p1;
        p1 = c;
        if (!stuffing)
            b[out++] = c;
    }
    return out;
}

int dxl_parse(dxl_parser_t *p, uint8_t c)
{
    switch (p->state) {
    case S_H1:
        p->state = (c == 0xFF) ? S_H2 : S_H1;
        return 0;
    case S_H2:
        p->state = (c == 0xFF) ? S_H3 : S_H1;
        return 0;
    case S_H3:
        p->state = (c == 0xFD) ? S_RSV : (c == 0xFF) ? S_H3 : S_H1;
        return 0;
    case S_RSV:
        p->state = (c == 0x00) ? S_ID : (c == 0xFF) ? S_H2 : S_H1;
        return 0;
    case S_ID:
        p->id = c;
        p->state = (c == 0xFF) ? S_H2 : S_LEN_L; /* ID 0xFF is reserved: treat as a new header */
        return 0;
    case S_LEN_L:
        p->length = c;
        p->state = S_LEN_H;
        return 0;
    case S_LEN_H:
        p->length |= (uint16_t)c << 8;
        if (p->length < 3 || p->length > DXL_RX_MAX) {
            p->state = (c == 0xFF) ? S_H2 : S_H1;
            return 0;
        }
        p->crc = dxl_crc(0, header, 4);
        p->crc = dxl_crc_update(p->crc, p->id);
        p->crc = dxl_crc_update(p->crc, (uint8_t)(p->length & 0xFF));
        p->crc = dxl_crc_update(p->crc, c);
        p->got = 0;
        p->state = S_BODY;
        return 0;
    default: /* S_BODY */
        /* an unstuffed header inside the body means the sender started over: follow it */
        if (c == 0x00 && p->got >= 3 && p->got <= p->length - 2 && p->body[p->got - 1] == 0xFD &&
            p->body[p->got - 2] == 0xFF && p->body[p->got - 3] == 0xFF) {
            p->state = S_ID;
            return 0;
        }
        p->body[p->got++] = c;
        if (p->got <= p->length - 2)
            p->crc = crc_byte(p->crc, c);
        if (p->got < p->length)
            return 0;
        p->state = S_H1;
        p->crc_ok = p->crc == (uint16_t)(p->body[p->length - 2] | (uint16_t)p->body[p->length - 1] << 8);
        uint16_t n = unstuff(p->body, (uint16_t)(p->length - 2));
        p->instruction = p->body[0];
        p->params = p->body + 1;
        p->n_params = (uint16_t)(n - 1);
        return 1;
    }
}

/* Stuffing: an FD that follows FF FF in the body gets a second FD. The body starts with 0x55 and the
 * error byte, neither of them FF, so a run can only start in the parameters; `run` counts the FFs. */
static inline uint8_t ff_run(uint8_t run, uint8_t c)
{
    return c != 0xFF ? 0 : run < 2 ? (uint8_t)(run + 1) : 2;
}

static uint16_t stuffed_count(const uint8_t *params, uint16_t n)
{
    uint16_t extra = 0;
    uint8_t run = 0;
    for (uint16_t i = 0; i < n; i++) {
        extra = (uint16_t)(extra + (params[i] == 0xFD && run == 2));
        run = ff_run(run, params[i]);
    }
    return extra;
}

void dxl_send_status(dxl_put_fn put, uint8_t id, uint8_t error, const uint8_t *params, uint16_t n)
{
    uint16_t length = (uint16_t)(n + 4 + stuffed_count(params, n)); /* instruction, error, params, CRC */
    uint8_t head[9] = {header[0], header[1], header[2], header[3], id, (uint8_t)(length & 0xFF),
                       (uint8_t)(length >> 8), DXL_STATUS, error};
    uint16_t crc = 0;
    for (uint8_t i = 0; i < sizeof head; i++) {
        crc = crc_byte(crc, head[i]);
        put(head[i]);
    }
    uint8_t run = 0;
    for (uint16_t i = 0; i < n; i++) {
        uint8_t c = params[i];
        crc = crc_byte(crc, c);
        put(c);
        if (c == 0xFD && run == 2) {
            crc = crc_byte(crc, 0xFD);
            put(0xFD);
        }
        run = ff_run(run, c);
    }
    put((uint8_t)(crc & 0xFF));
    put((uint8_t)(crc >> 8));
}
