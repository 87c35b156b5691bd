/* Dynamixel Protocol 2.0 framing: CRC-16, a byte-at-a-time packet parser and a status-packet
 * writer. Kept apart from the control table so the wire format can be tested on its own.
 * Facts from the ROBOTIS e-manual, "DYNAMIXEL Protocol 2.0". */
#ifndef DXL_H
#define DXL_H

#include <stdint.h>

#define DXL_BROADCAST 0xFE

enum {
    DXL_PING = 0x01, DXL_READ = 0x02, DXL_WRITE = 0x03, DXL_REG_WRITE = 0x04, DXL_ACTION = 0x05,
    DXL_FACTORY_RESET = 0x06, DXL_REBOOT = 0x08, DXL_CLEAR = 0x10, DXL_STATUS = 0x55,
    DXL_SYNC_READ = 0x82, DXL_SYNC_WRITE = 0x83, DXL_FAST_SYNC_READ = 0x8A,
    DXL_BULK_READ = 0x92, DXL_BULK_WRITE = 0x93
};

/* The error byte of a status packet: a result number in bits 0-6, the Alert flag in bit 7. */
enum {
    DXL_OK = 0, DXL_ERR_RESULT_FAIL = 1, DXL_ERR_INSTRUCTION = 2, DXL_ERR_CRC = 3,
    DXL_ERR_DATA_RANGE = 4, DXL_ERR_DATA_LENGTH = 5, DXL_ERR_DATA_LIMIT = 6, DXL_ERR_ACCESS = 7,
    DXL_ALERT = 0x80
};

#ifndef DXL_RX_MAX
#define DXL_RX_MAX 256 /* longest packet body (instruction, parameters, CRC) accepted */
#endif

/* CRC-16 of Protocol 2.0 (polynomial 0x8005, initial value 0, no reflection). */
uint16_t dxl_crc_update(uint16_t crc, uint8_t byte);
uint16_t dxl_crc(uint16_t crc, const uint8_t *data, uint16_t n);

typedef struct {
    uint8_t state;
    uint8_t id;
    uint16_t length;          /* LEN field: instruction + parameters + CRC, stuffed */
    uint16_t got;             /* body bytes received so far */
    uint16_t crc;             /* running CRC over header .. last parameter */
    uint8_t body[DXL_RX_MAX]; /* instruction, parameters (unstuffed once complete), CRC */
    /* valid after dxl_parse returned 1, until the next call: */
    uint8_t instruction;
    uint8_t crc_ok;
    uint16_t n_params;
    const uint8_t *params;
} dxl_parser_t;

void dxl_parser_init(dxl_parser_t *p);

/* Feed one received byte; returns 1 when it completed a packet (see the fields above).
 * Garbage, packets longer than DXL_RX_MAX and packets cut by a new header are skipped. */
int dxl_parse(dxl_parser_t *p, uint8_t byte);

/* Byte sink for the writer: the target's UART, or a buffer in the host tests. */
typedef void (*dxl_put_fn)(uint8_t byte);

/* Send a status packet for `id`: header, ID, LEN, 0x55, error, params, CRC, with byte stuffing
 * (0xFD after every FF FF FD in instruction..params) and LEN counting the stuffed bytes. */
void dxl_send_status(dxl_put_fn put, uint8_t id, uint8_t error, const uint8_t *params, uint16_t n);

#endif
