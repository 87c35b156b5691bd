/* Dynamixel Protocol 2.0 framing (see dxl.h): the part of the firmware that must agree byte for
 * byte with dynamixel_sdk, so it has no knowledge of registers or hardware. */
#include "dxl.h"

#include <stddef.h>

#include "hal.h"

/* CRC-16/0x8005 four bits at a time: a 16-entry table the compiler computes, so no table of magic
 * numbers has to be trusted; each entry is the CRC of one nibble shifted through four steps. */
#define CRC_STEP(c) ((uint16_t)(((c) & 0x8000u) ? (((c) << 1) ^ 0x8005u) : ((c) << 1)))
#define CRC_NIBBLE(n) CRC_STEP(CRC_STEP(CRC_STEP(CRC_STEP((uint16_t)((n) << 12)))))
static const uint16_t crc_nibble[16] FLASH = {
    CRC_NIBBLE(0), CRC_NIBBLE(1), CRC_NIBBLE(2), CRC_NIBBLE(3), CRC_NIBBLE(4), CRC_NIBBLE(5),
    CRC_NIBBLE(6), CRC_NIBBLE(7), CRC_NIBBLE(8), CRC_NIBBLE(9), CRC_NIBBLE(10), CRC_NIBBLE(11),
    CRC_NIBBLE(12), CRC_NIBBLE(13), CRC_NIBBLE(14), CRC_NIBBLE(15)};

uint16_t dxl_crc_update(uint16_t crc, uint8_t byte)
{
    crc = (uint16_t)(crc << 4) ^ flash_word(&crc_nibble[((crc >> 12) ^ (byte >> 4)) & 0x0F]);
    crc = (uint16_t)(crc << 4) ^ flash_word(&crc_nibble[((crc >> 12) ^ byte) & 0x0F]);
    return crc;
}

uint16_t dxl_crc(uint16_t crc, const uint8_t *data, uint16_t n)
{
    while (n--)
        crc = dxl_crc_update(crc, *data++);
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
            p->crc = dxl_crc_update(p->crc, c);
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

/* Whether `c` completes FF FF FD in the unstuffed bytes, so a stuffing FD must follow it. */
static int completes_header(uint8_t *last2, uint8_t c)
{
    int hit = last2[0] == 0xFF && last2[1] == 0xFF && c == 0xFD;
    last2[0] = last2[1];
    last2[1] = c;
    return hit;
}

static dxl_put_fn sink;
static uint16_t out_crc;

static void emit(uint8_t c)
{
    out_crc = dxl_crc_update(out_crc, c);
    sink(c);
}

/* The body of a status packet is 0x55, the error byte, then the parameters. */
static uint8_t body_byte(uint8_t error, const uint8_t *params, uint16_t i)
{
    return i == 0 ? DXL_STATUS : i == 1 ? error : params[i - 2];
}

void dxl_send_status(dxl_put_fn put, uint8_t id, uint8_t error, const uint8_t *params, uint16_t n)
{
    uint8_t last2[2] = {0, 0};
    uint16_t length = (uint16_t)(n + 4); /* instruction, error, params, CRC ... */
    for (uint16_t i = 0; i < n + 2; i++)
        length = (uint16_t)(length + completes_header(last2, body_byte(error, params, i))); /* ... stuffing */

    sink = put;
    out_crc = 0;
    for (uint8_t i = 0; i < 4; i++)
        emit(header[i]);
    emit(id);
    emit((uint8_t)(length & 0xFF));
    emit((uint8_t)(length >> 8));
    last2[0] = last2[1] = 0;
    for (uint16_t i = 0; i < n + 2; i++) {
        uint8_t c = body_byte(error, params, i);
        emit(c);
        if (completes_header(last2, c))
            emit(0xFD);
    }
    uint16_t crc = out_crc;
    put((uint8_t)(crc & 0xFF));
    put((uint8_t)(crc >> 8));
}
