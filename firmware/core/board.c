#include "board.h"

#include "cobs.h"
#include "crc16.h"

#define HEADER_BYTES 3u
#define CRC_BYTES 2u

static const uint16_t VENTED_MV[BOARD_CHANNELS] = {0, 0, 0};

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

static uint8_t *put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFF);
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}

static uint8_t *put_u32(uint8_t *p, uint32_t v)
{
    p = put_u16(p, (uint16_t)(v & 0xFFFF));
    return put_u16(p, (uint16_t)(v >> 16));
}

static bool all_zero(const uint16_t mv[BOARD_CHANNELS])
{
    return mv[0] == 0 && mv[1] == 0 && mv[2] == 0;
}

static uint16_t saturate_u16(uint64_t v) { return v > 0xFFFF ? 0xFFFF : (uint16_t)v; }

uint32_t board_mv_to_counts(uint16_t mv, uint32_t full_counts)
{
    if (mv >= BOARD_FULL_SCALE_MV)
        return full_counts;
    return ((uint32_t)mv * full_counts + BOARD_FULL_SCALE_MV / 2) / BOARD_FULL_SCALE_MV;
}

/* -- sending ---------------------------------------------------------------------------- */

/* payload: what follows type and seq. Adds seq, CRC, COBS and the delimiter. */
static void send_packet(struct board *b, uint8_t type, const uint8_t *payload, size_t n)
{
    uint8_t packet[BOARD_MAX_PACKET];
    uint8_t wire[BOARD_MAX_FRAME + 1];
    packet[0] = type;
    put_u16(&packet[1], b->tx_seq);
    for (size_t i = 0; i < n; i++)
        packet[HEADER_BYTES + i] = payload[i];
    size_t body = HEADER_BYTES + n;
    put_u16(&packet[body], crc16_ccitt_false(packet, body));
    size_t len = cobs_encode(packet, body + CRC_BYTES, wire);
    wire[len++] = 0x00;
    b->tx_seq = (uint16_t)(b->tx_seq + 1);
    b->hal->send(b->hal->ctx, wire, len);
}

static uint8_t *put_monitors(struct board *b, uint8_t *q)
{
    uint16_t mv[BOARD_CHANNELS] = {0, 0, 0};
    if (b->hal->read_monitors)
        b->hal->read_monitors(b->hal->ctx, mv);
    for (int i = 0; i < BOARD_CHANNELS; i++)
        q = put_u16(q, mv[i] > BOARD_FULL_SCALE_MV ? BOARD_FULL_SCALE_MV : mv[i]);
    return q;
}

static void send_ack(struct board *b, uint16_t acked)
{
    uint8_t p[17], *q = put_u16(p, acked);
    *q++ = b->state;
    q = put_u16(q, b->faults);
    for (int i = 0; i < BOARD_CHANNELS; i++)
        q = put_u16(q, b->mv[i]);
    put_monitors(b, q);
    send_packet(b, MSG_ACK, p, sizeof p);
}

static void send_nak(struct board *b, uint16_t acked, uint8_t reason)
{
    uint8_t p[6], *q = put_u16(p, acked);
    *q++ = reason;
    *q++ = b->state;
    put_u16(q, b->faults);
    send_packet(b, MSG_NAK, p, sizeof p);
}

static void send_status(struct board *b, uint16_t acked, uint64_t now_us)
{
    uint8_t p[26], *q = put_u16(p, acked);
    *q++ = b->state;
    q = put_u16(q, b->faults);
    for (int i = 0; i < BOARD_CHANNELS; i++)
        q = put_u16(q, b->mv[i]);
    q = put_u16(q, b->watchdog_ms);
    /* rounded to the nearest ms, wrapping after 49.7 days as the wire's u32 does */
    q = put_u32(q, (uint32_t)((now_us - b->booted_us + 500u) / 1000u));
    q = put_u16(q, b->bad_frames);
    *q++ = BOARD_PROTOCOL_VERSION;
    put_monitors(b, q);
    send_packet(b, MSG_STATUS, p, sizeof p);
}

static void send_fault(struct board *b, uint16_t new_faults, uint64_t now_us)
{
    uint64_t since_us = now_us - (b->fed_since_boot ? b->last_fed_us : b->booted_us);
    uint8_t p[7], *q = put_u16(p, new_faults);
    *q++ = b->state;
    q = put_u16(q, b->faults);
    put_u16(q, saturate_u16((since_us + 500u) / 1000u));
    send_packet(b, MSG_FAULT, p, sizeof p);
}

/* -- outputs and the watchdog ------------------------------------------------------------ */

static void trip(struct board *b, uint16_t fault, enum board_vent_reason reason, uint64_t now_us);

/* Drive the outputs; false (and tripped INTERNAL) if the hardware refused. */
static bool drive(struct board *b, const uint16_t mv[BOARD_CHANNELS], uint64_t now_us)
{
    bool changed = false;
    bool ok = b->hal->drive(b->hal->ctx, mv);
    for (int i = 0; i < BOARD_CHANNELS; i++) {
        uint16_t value = ok ? mv[i] : 0;
        changed |= b->mv[i] != value;
        b->mv[i] = value;
    }
    if (changed && b->hal->outputs_changed)
        b->hal->outputs_changed(b->hal->ctx, b->mv, now_us);
    if (!ok)
        trip(b, FAULT_INTERNAL, VENT_INTERNAL, now_us);
    return ok;
}

/* Every output to 0 V; false if the output stage refused (the caller latches INTERNAL: the
   host must then vent upstream of the regulators). */
static bool vent_outputs(struct board *b, enum board_vent_reason reason, uint64_t now_us)
{
    bool ok = b->hal->drive(b->hal->ctx, VENTED_MV);
    bool changed = !all_zero(b->mv);
    for (int i = 0; i < BOARD_CHANNELS; i++)
        b->mv[i] = 0;
    if (changed && b->hal->outputs_changed)
        b->hal->outputs_changed(b->hal->ctx, b->mv, now_us);
    if (b->hal->vented)
        b->hal->vented(b->hal->ctx, reason, now_us);
    return ok;
}

static void trip(struct board *b, uint16_t fault, enum board_vent_reason reason, uint64_t now_us)
{
    if (!vent_outputs(b, reason, now_us)) /* outputs to 0 V first, then the report */
        fault |= FAULT_INTERNAL;
    b->faults |= fault;
    b->state = STATE_TRIPPED;
    b->watchdog_running = false;
    send_fault(b, fault, now_us);
}

static void feed(struct board *b, uint64_t now_us)
{
    b->last_fed_us = now_us;
    b->fed_since_boot = true;
    /* The countdown runs whenever there is something to guard: not while tripped. */
    b->watchdog_running = b->state != STATE_TRIPPED;
    b->deadline_us = now_us + (uint64_t)b->watchdog_ms * 1000u;
    if (b->hal->fed)
        b->hal->fed(b->hal->ctx, now_us);
}

bool board_watchdog(struct board *b, uint64_t now_us)
{
    if (!b->watchdog_running || now_us < b->deadline_us)
        return false;
    b->watchdog_trips++;
    trip(b, FAULT_WATCHDOG, VENT_WATCHDOG, now_us);
    return true;
}

void board_internal_fault(struct board *b, uint64_t now_us)
{
    trip(b, FAULT_INTERNAL, VENT_INTERNAL, now_us);
}

bool board_deadline_us(const struct board *b, uint64_t *deadline_us)
{
    if (!b->watchdog_running)
        return false;
    *deadline_us = b->deadline_us;
    return true;
}

/* -- commands ---------------------------------------------------------------------------- */

static size_t host_payload_size(uint8_t type)
{
    switch (type) {
    case MSG_SET_VOLTAGES: return 6;
    case MSG_CONFIGURE: return 2;
    case MSG_VENT:
    case MSG_HEARTBEAT:
    case MSG_CLEAR_FAULTS: return 0;
    default: return SIZE_MAX;
    }
}

static void execute(struct board *b, uint8_t type, uint16_t seq, const uint8_t *payload,
                    uint64_t now_us)
{
    switch (type) {
    case MSG_SET_VOLTAGES: {
        if (b->state == STATE_TRIPPED) {
            send_nak(b, seq, NAK_TRIPPED);
            return;
        }
        uint16_t mv[BOARD_CHANNELS];
        for (int i = 0; i < BOARD_CHANNELS; i++) {
            mv[i] = get_u16(&payload[2 * i]);
            if (mv[i] > BOARD_FULL_SCALE_MV) {
                send_nak(b, seq, NAK_OUT_OF_RANGE);
                return;
            }
        }
        if (!drive(b, mv, now_us)) {
            send_nak(b, seq, NAK_TRIPPED); /* tripped INTERNAL just now, FAULT sent */
            return;
        }
        b->state = STATE_ACTIVE;
        feed(b, now_us);
        break;
    }
    case MSG_VENT:
        if (b->state != STATE_TRIPPED)
            b->state = STATE_VENTED;
        if (!vent_outputs(b, VENT_COMMAND, now_us))
            trip(b, FAULT_INTERNAL, VENT_INTERNAL, now_us); /* FAULT sent; then the ACK */
        feed(b, now_us);
        break;
    case MSG_HEARTBEAT:
        /* While pressurised only fresh set-points keep the chambers up. */
        if (all_zero(b->mv))
            feed(b, now_us);
        send_status(b, seq, now_us);
        return;
    case MSG_CONFIGURE: {
        uint16_t ms = get_u16(payload);
        if (!all_zero(b->mv)) {
            send_nak(b, seq, NAK_NOT_VENTED);
            return;
        }
        if (ms < BOARD_MIN_WATCHDOG_MS || ms > BOARD_MAX_WATCHDOG_MS) {
            send_nak(b, seq, NAK_OUT_OF_RANGE);
            return;
        }
        b->watchdog_ms = ms;
        feed(b, now_us);
        break;
    }
    case MSG_CLEAR_FAULTS:
        b->faults = 0;
        if (b->state == STATE_TRIPPED)
            b->state = STATE_VENTED;
        feed(b, now_us);
        break;
    default:
        return; /* not reached: handle_packet checked the type */
    }
    send_ack(b, seq);
}

static void count_bad(struct board *b)
{
    if (b->bad_frames != 0xFFFF)
        b->bad_frames++;
}

static void handle_packet(struct board *b, const uint8_t *packet, size_t len, uint64_t now_us)
{
    if (len < HEADER_BYTES + CRC_BYTES) {
        count_bad(b);
        return;
    }
    size_t body = len - CRC_BYTES;
    if (crc16_ccitt_false(packet, body) != get_u16(&packet[body])) {
        count_bad(b); /* its seq cannot be trusted: silence, the host's timeout recovers */
        return;
    }
    uint8_t type = packet[0];
    uint16_t seq = get_u16(&packet[1]);
    size_t payload = body - HEADER_BYTES;
    b->frames++;
    size_t expected = host_payload_size(type);
    if (expected == SIZE_MAX) {
        /* Board-side types (ACK, NAK, STATUS, FAULT) are not commands either: a valid frame
           has a trustworthy seq, so it is answered, whatever its length. */
        send_nak(b, seq, NAK_UNKNOWN_TYPE);
        return;
    }
    if (payload != expected) {
        send_nak(b, seq, NAK_BAD_LENGTH);
        return;
    }
    execute(b, type, seq, &packet[HEADER_BYTES], now_us);
}

static void end_of_frame(struct board *b, uint64_t now_us)
{
    uint8_t packet[BOARD_MAX_FRAME];
    size_t len = 0;
    if (b->rx_overflow)
        count_bad(b);
    else if (b->rx_len > 0) {
        if (!cobs_decode(b->rx, b->rx_len, packet, &len) || len > BOARD_MAX_PACKET)
            count_bad(b);
        else
            handle_packet(b, packet, len, now_us);
    } /* an empty frame (0x00 0x00) is legal and ignored */
    b->rx_len = 0;
    b->rx_overflow = false;
}

void board_receive(struct board *b, const uint8_t *data, size_t len, uint64_t now_us)
{
    board_watchdog(b, now_us); /* a trip that is due happens before new commands count */
    for (size_t i = 0; i < len; i++) {
        uint8_t byte = data[i];
        if (byte == 0x00) {
            end_of_frame(b, now_us);
        } else if (b->rx_len < sizeof b->rx) {
            b->rx[b->rx_len++] = byte;
        } else {
            b->rx_overflow = true; /* discarded at the next delimiter, counted once */
        }
    }
}

void board_boot(struct board *b, const struct board_hal *hal, uint64_t now_us, uint16_t faults)
{
    *b = (struct board){0};
    b->hal = hal;
    b->booted_us = now_us;
    b->watchdog_ms = BOARD_DEFAULT_WATCHDOG_MS;
    b->state = STATE_TRIPPED;
    b->faults = (uint16_t)(faults | FAULT_POWER_ON);
    b->mv[0] = b->mv[1] = b->mv[2] = 1; /* unknown until driven: force the change report */
    if (!vent_outputs(b, VENT_POWER_ON, now_us))
        b->faults |= FAULT_INTERNAL;
    send_fault(b, b->faults, now_us);
}
