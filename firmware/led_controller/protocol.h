/*
 * Relief LED controller: serial protocol core (see ../PROTOCOL.md).
 *
 * Plain C99 with no Arduino or AVR dependency: the same file builds into the
 * firmware (avr-gcc) and into the host unit tests (gcc/g++). It owns the
 * controller's logical state (channel levels, watchdog, trigger pulse, retry
 * cache, counters); the hardware layer (main.c) only feeds received bytes,
 * sends the reply it gets back and copies the levels to the pins.
 *
 * Time is a free-running millisecond counter supplied by the caller; all
 * comparisons are wrap-safe (unsigned subtraction).
 */
#ifndef RELIEF_PROTOCOL_H
#define RELIEF_PROTOCOL_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define PROTO_VERSION      "1.0.0"   /* firmware version reported by ID */
#define PROTO_REVISION     1         /* protocol revision reported by ID */
#define PROTO_RING         24        /* WS2812 ring LEDs: channels 0..23 */
#define PROTO_STRIPS       4         /* PWM strips: channels 24..27 */
#define PROTO_CHANNELS     (PROTO_RING + PROTO_STRIPS)
#define PROTO_LINE_MAX     48        /* bytes of a command line before '\n' */
#define PROTO_REPLY_MAX    128       /* bytes of a reply line including "\n" */
#define PROTO_WDOG_DEFAULT 2000u     /* ms of host silence before all-off */
#define PROTO_WDOG_MIN     50u       /* smallest non-zero watchdog, ms */
#define PROTO_WDOG_MAX     60000u    /* largest watchdog, ms */
#define PROTO_TRIG_MAX     1000u     /* longest trigger pulse, ms */

typedef struct {
    /* logical output state, 0..255 per channel */
    uint8_t level[PROTO_CHANNELS];
    uint8_t outputs_dirty;           /* set when level[] changed; hardware clears it */

    /* watchdog */
    uint16_t watchdog_ms;            /* 0 = disabled */
    uint32_t last_host_ms;           /* time of the last valid (CRC-checked) line */

    /* camera trigger pulse */
    uint8_t trigger_active;
    uint32_t trigger_start_ms;
    uint16_t trigger_ms;

    /* retry cache: the reply to the last executed line, keyed by seq + CRC */
    uint8_t have_last, last_seq, last_crc;
    char cache[PROTO_REPLY_MAX];
    uint8_t cache_len;

    /* line assembly */
    char line[PROTO_LINE_MAX + 1];
    uint8_t len, overflow;

    /* counters reported by STAT (wrap at 65536) */
    uint16_t n_exec, n_dup, n_err, n_crc, n_wdt, n_trig;

    const char *serial;              /* controller serial number reported by ID */
} proto_t;

/* CRC-8, polynomial 0x07, init 0x00, no reflection, no final xor (CRC-8/SMBUS). */
uint8_t proto_crc8(const char *data, uint8_t len);

/* Reset to power-on state: all off, default watchdog, empty cache. */
void proto_init(proto_t *p, const char *serial, uint32_t now_ms);

/*
 * Feed one received byte. When the byte completes a line that needs an
 * answer, the reply (terminated by "\n", not NUL-terminated) is written to
 * `out` (PROTO_REPLY_MAX bytes) and its length returned; otherwise 0.
 * The hardware layer must apply `outputs_dirty` (and the trigger) before
 * sending the reply, so an acknowledged command is already visible.
 */
uint8_t proto_feed(proto_t *p, uint8_t byte, uint32_t now_ms, char *out);

/*
 * Advance time: ends a finished trigger pulse and applies the watchdog.
 * Returns 1 when the watchdog switched the lights off on this call.
 */
uint8_t proto_tick(proto_t *p, uint32_t now_ms);

#ifdef __cplusplus
}
#endif

#endif
