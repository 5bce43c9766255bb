/*
 * Relief LED controller: serial protocol core. Spec: ../PROTOCOL.md.
 *
 * No printf (kept small for the ATmega328P): replies are built with the tiny
 * appenders below. Every path through handle_line() produces exactly one
 * reply, so no input line can leave the host without an answer.
 */
#include "protocol.h"

#include <string.h>

/* ---- reply builder --------------------------------------------------- */

typedef struct {
    char *buf;
    uint8_t len;
} outbuf_t;

static void put_str(outbuf_t *o, const char *s)
{
    /* keep room for "*HH\n" */
    while (*s && o->len < PROTO_REPLY_MAX - 4)
        o->buf[o->len++] = *s++;
}

static void put_uint(outbuf_t *o, uint32_t v)
{
    char tmp[11];
    uint8_t n = 0;
    do {
        tmp[n++] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    while (n && o->len < PROTO_REPLY_MAX - 4)
        o->buf[o->len++] = tmp[--n];
}

static const char HEX[] = "0123456789ABCDEF";

static void put_hex(outbuf_t *o, uint8_t v)
{
    if (o->len < PROTO_REPLY_MAX - 5) {
        o->buf[o->len++] = HEX[v >> 4];
        o->buf[o->len++] = HEX[v & 15u];
    }
}

/* Append "*HH\n" over everything written so far; return the total length. */
static uint8_t finish(outbuf_t *o)
{
    uint8_t crc = proto_crc8(o->buf, o->len);
    o->buf[o->len++] = '*';
    o->buf[o->len++] = HEX[crc >> 4];
    o->buf[o->len++] = HEX[crc & 15u];
    o->buf[o->len++] = '\n';
    return o->len;
}

/* ---- helpers --------------------------------------------------------- */

uint8_t proto_crc8(const char *data, uint8_t len)
{
    uint8_t crc = 0;
    for (uint8_t i = 0; i < len; i++) {
        crc ^= (uint8_t)data[i];
        for (uint8_t b = 0; b < 8; b++)
            crc = (crc & 0x80u) ? (uint8_t)((crc << 1) ^ 0x07u) : (uint8_t)(crc << 1);
    }
    return crc;
}

static int hex_digit(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    return -1;
}

/* Decimal token of 1..5 digits, value <= 65535. Returns 0 on success. */
static int parse_uint(const char *tok, uint16_t *value)
{
    uint32_t v = 0;
    uint8_t n = 0;
    for (; *tok; tok++, n++) {
        if (*tok < '0' || *tok > '9' || n >= 5) return -1;
        v = v * 10u + (uint32_t)(*tok - '0');
    }
    if (n == 0 || v > 65535u) return -1;
    *value = (uint16_t)v;
    return 0;
}

/* Case-insensitive equality of a token with an upper-case keyword. */
static int keyword(const char *tok, const char *kw)
{
    for (; *tok && *kw; tok++, kw++) {
        char c = (*tok >= 'a' && *tok <= 'z') ? (char)(*tok - 32) : *tok;
        if (c != *kw) return 0;
    }
    return *tok == 0 && *kw == 0;
}

static void all_off(proto_t *p)
{
    memset(p->level, 0, sizeof p->level);
    p->outputs_dirty = 1;
}

/* ---- public API ------------------------------------------------------ */

void proto_init(proto_t *p, const char *serial, uint32_t now_ms)
{
    memset(p, 0, sizeof *p);
    p->watchdog_ms = PROTO_WDOG_DEFAULT;
    p->last_host_ms = now_ms;
    p->serial = serial;
    p->outputs_dirty = 1;
}

uint8_t proto_tick(proto_t *p, uint32_t now_ms)
{
    /* ">": the start tick may be up to 1 ms old, so the pulse lasts at least ~ms */
    if (p->trigger_active && (uint32_t)(now_ms - p->trigger_start_ms) > p->trigger_ms)
        p->trigger_active = 0;
    if (p->watchdog_ms == 0 || (uint32_t)(now_ms - p->last_host_ms) < p->watchdog_ms)
        return 0;
    for (uint8_t i = 0; i < PROTO_CHANNELS; i++) {
        if (p->level[i]) {
            all_off(p);
            p->n_wdt++;
            /* the lights changed without a command: a retry must not replay */
            p->have_last = 0;
            return 1;
        }
    }
    return 0;
}

/* Error reply for a line whose sequence number cannot be trusted. */
static uint8_t frame_error(proto_t *p, char *out, const char *code, const char *reason)
{
    outbuf_t o = {out, 0};
    p->n_err++;
    put_str(&o, "- ERR ");
    put_str(&o, code);
    put_str(&o, " ");
    put_str(&o, reason);
    return finish(&o);
}

/* Execute the command tokens; write "OK ..." or "ERR ..." after the seq. */
static void execute(proto_t *p, char **tok, uint8_t ntok, uint32_t now_ms, outbuf_t *o)
{
    const char *cmd = tok[0];
    uint16_t a = 0, b = 0;
    uint8_t nargs = (uint8_t)(ntok - 1);
    const char *err = 0, *why = 0;

    if (keyword(cmd, "ID") || keyword(cmd, "OFF") || keyword(cmd, "STATE") ||
        keyword(cmd, "STAT") || keyword(cmd, "PING")) {
        if (nargs != 0) { err = "E_ARG"; why = "takes no arguments"; }
    } else if (keyword(cmd, "ONLY") || keyword(cmd, "SET")) {
        if (nargs != 2) { err = "E_ARG"; why = "needs CHANNEL LEVEL"; }
        else if (parse_uint(tok[1], &a) || parse_uint(tok[2], &b)) {
            err = "E_ARG"; why = "CHANNEL and LEVEL must be decimal numbers";
        } else if (a >= PROTO_CHANNELS) { err = "E_RANGE"; why = "channel must be 0..27"; }
        else if (b > 255u) { err = "E_RANGE"; why = "level must be 0..255"; }
    } else if (keyword(cmd, "TRIG") || keyword(cmd, "WDOG")) {
        if (nargs != 1) { err = "E_ARG"; why = "needs MILLISECONDS"; }
        else if (parse_uint(tok[1], &a)) { err = "E_ARG"; why = "MILLISECONDS must be a decimal number"; }
        else if (keyword(cmd, "TRIG")) {
            if (a == 0 || a > PROTO_TRIG_MAX) { err = "E_RANGE"; why = "pulse must be 1..1000 ms"; }
            else if (p->trigger_active) { err = "E_BUSY"; why = "trigger pulse in progress"; }
        } else if (a != 0 && (a < PROTO_WDOG_MIN || a > PROTO_WDOG_MAX)) {
            err = "E_RANGE"; why = "watchdog must be 0 (off) or 50..60000 ms";
        }
    } else {
        err = "E_CMD"; why = "unknown command";
    }

    if (err) {
        p->n_err++;
        put_str(o, "ERR ");
        put_str(o, err);
        put_str(o, " ");
        put_str(o, why);
        return;
    }

    p->n_exec++;
    put_str(o, "OK ");
    if (keyword(cmd, "ID")) {
        put_str(o, "ID relief-led " PROTO_VERSION " proto=");
        put_uint(o, PROTO_REVISION);
        put_str(o, " ch=");
        put_uint(o, PROTO_CHANNELS);
        put_str(o, " ring=");
        put_uint(o, PROTO_RING);
        put_str(o, " strips=");
        put_uint(o, PROTO_STRIPS);
        put_str(o, " wdog=");
        put_uint(o, p->watchdog_ms);
        put_str(o, " caps=ring,strips,trigger,watchdog serial=");
        put_str(o, p->serial ? p->serial : "none");
    } else if (keyword(cmd, "OFF")) {
        all_off(p);
        put_str(o, "OFF");
    } else if (keyword(cmd, "STATE")) {
        put_str(o, "STATE ");
        for (uint8_t i = 0; i < PROTO_CHANNELS; i++)
            put_hex(o, p->level[i]);
    } else if (keyword(cmd, "STAT")) {
        put_str(o, "STAT exec=");
        put_uint(o, p->n_exec);
        put_str(o, " dup=");
        put_uint(o, p->n_dup);
        put_str(o, " err=");
        put_uint(o, p->n_err);
        put_str(o, " crc=");
        put_uint(o, p->n_crc);
        put_str(o, " wdt=");
        put_uint(o, p->n_wdt);
        put_str(o, " trig=");
        put_uint(o, p->n_trig);
        put_str(o, " up=");
        put_uint(o, now_ms);
    } else if (keyword(cmd, "PING")) {
        put_str(o, "PING");
    } else if (keyword(cmd, "ONLY") || keyword(cmd, "SET")) {
        if (keyword(cmd, "ONLY")) {
            memset(p->level, 0, sizeof p->level);
            put_str(o, "ONLY ");
        } else {
            put_str(o, "SET ");
        }
        p->level[a] = (uint8_t)b;
        p->outputs_dirty = 1;
        put_uint(o, a);
        put_str(o, " ");
        put_uint(o, b);
    } else if (keyword(cmd, "TRIG")) {
        p->trigger_active = 1;
        p->trigger_start_ms = now_ms;
        p->trigger_ms = a;
        p->n_trig++;
        put_str(o, "TRIG ");
        put_uint(o, a);
    } else { /* WDOG */
        p->watchdog_ms = a;
        put_str(o, "WDOG ");
        put_uint(o, a);
    }
}

static uint8_t handle_line(proto_t *p, uint32_t now_ms, char *out)
{
    char *line = p->line;
    uint8_t len = p->len, star = 0, found = 0;

    if (p->overflow)
        return frame_error(p, out, "E_LONG", "line longer than 48 bytes");
    if (len == 0)
        return 0; /* a bare newline is not a command: ignored */
    for (uint8_t i = 0; i < len; i++) {
        if ((uint8_t)line[i] < 0x20u || (uint8_t)line[i] > 0x7Eu)
            return frame_error(p, out, "E_FRAME", "non-printable byte");
        if (line[i] == '*') { star = i; found = 1; }
    }
    if (!found || len - star != 3)
        return frame_error(p, out, "E_FRAME", "line must end with *HH (CRC-8)");
    int hi = hex_digit(line[star + 1]), lo = hex_digit(line[star + 2]);
    if (hi < 0 || lo < 0)
        return frame_error(p, out, "E_FRAME", "CRC must be two hex digits");
    uint8_t crc = proto_crc8(line, star);
    if (crc != (uint8_t)(hi << 4 | lo)) {
        char reason[] = "checksum mismatch, expected HH";
        reason[sizeof reason - 3] = HEX[crc >> 4];
        reason[sizeof reason - 2] = HEX[crc & 15u];
        p->n_crc++;
        return frame_error(p, out, "E_CRC", reason);
    }

    /* a well-formed line: the host is alive */
    p->last_host_ms = now_ms;

    uint16_t seq = 0;
    uint8_t i = 0;
    while (i < star && i < 4 && line[i] >= '0' && line[i] <= '9')
        seq = (uint16_t)(seq * 10u + (uint16_t)(line[i++] - '0'));
    if (i == 0 || i > 3 || seq > 255u || i >= star || line[i] != ' ')
        return frame_error(p, out, "E_FRAME", "sequence number must be 0..255 followed by a space");

    if (p->have_last && p->last_seq == seq && p->last_crc == crc) {
        p->n_dup++;
        memcpy(out, p->cache, p->cache_len);
        return p->cache_len;
    }

    /* tokenize the body in place: split on runs of spaces */
    char *tok[4];
    uint8_t ntok = 0;
    line[star] = 0;
    for (char *c = line + i; *c;) {
        while (*c == ' ') *c++ = 0;
        if (!*c) break;
        if (ntok == 4) { ntok = 5; break; }
        tok[ntok++] = c;
        while (*c && *c != ' ') c++;
    }

    outbuf_t o = {p->cache, 0};
    put_uint(&o, seq);
    put_str(&o, " ");
    if (ntok == 0) {
        p->n_err++;
        put_str(&o, "ERR E_CMD empty command");
    } else if (ntok > 4) {
        p->n_err++;
        put_str(&o, "ERR E_ARG too many arguments");
    } else {
        execute(p, tok, ntok, now_ms, &o);
    }
    p->cache_len = finish(&o);
    p->have_last = 1;
    p->last_seq = (uint8_t)seq;
    p->last_crc = crc;
    memcpy(out, p->cache, p->cache_len);
    return p->cache_len;
}

uint8_t proto_feed(proto_t *p, uint8_t byte, uint32_t now_ms, char *out)
{
    if (byte == '\r')
        return 0; /* CRLF from terminals is accepted */
    if (byte != '\n') {
        if (p->len < PROTO_LINE_MAX)
            p->line[p->len++] = (char)byte;
        else
            p->overflow = 1;
        return 0;
    }
    uint8_t n = handle_line(p, now_ms, out);
    p->len = 0;
    p->overflow = 0;
    return n;
}
