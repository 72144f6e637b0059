/* The wire's limit in C: write pre-encoded frames to N sockets, nothing else.
 *
 * Same behaviour as wirelimit.py: connect to the feeder, and for every 3,848-byte frame
 * received stamp t (arrival, Unix seconds) into a pre-encoded message of the relay's
 * shape (templates written by wirelimit.py), frame it for WebSocket once per format, and
 * write the same bytes to every connection with non-blocking send(); a connection whose
 * socket buffer is full (EAGAIN) misses the frame; a partial write is finished via EPOLLOUT
 * before that connection gets another frame.
 *
 * With WIRELIMIT_URING=1 in the environment, the sends of a frame go to the kernel as
 * io_uring batches (relay/_uring.h, the code the relay's C fan-out uses; information:
 * the wire limit of a sender with one system call per 256 sockets instead of one each).
 *
 * With WIRELIMIT_JOIN=1 in the environment, the frames of one read (every frame the
 * feeder's socket holds when it is read, up to JOIN_MAX) are written joined, one send per
 * connection, as the relay's Hub.batch does: the limit of a sender that joins them.
 *
 * usage: wirelimit-c FEEDER_PORT WS_PORT TCP_PORT TCP_FORMAT JSON_TPL JSON_T_OFF JSON_SEQ_OFF
 *                    MSGPACK_TPL MSGPACK_T_OFF MSGPACK_SEQ_OFF
 *   (seq: 7 ASCII digits, 1000000 + n % 9000000, in JSON; a big-endian u32 in msgpack)
 *   ports of 0 are not opened; TCP_FORMAT is binary, json, msgpack, or - (negotiated:
 *   first line = options, answered by one hello line). 127.0.0.1 only.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

#include "../relay/_uring.h"

#define FRAME_BYTES (64 + 4 * 946)
#define MAXFD 65536
enum { F_JSON, F_MSGPACK, F_BINARY, NFMT };
static const char *HELLO = "{\"type\":\"hello\",\"relay\":\"wirelimit-c\"}";

static void drop_client(int fd);

typedef struct {
    int used, ws, live, fmt, hs;
    char in[4096];
    int inlen;
    char *pend;
    size_t pend_len, pend_off;
} client_t;

static client_t *cl;
static int epfd, maxfd;

#define JOIN_MAX 16

static int use_uring;
static int to_fd[MAXFD];
static const char *to_buf[MAXFD];
static size_t to_len[MAXFD];
static ssize_t took[MAXFD];

/* The same bytes to every live connection, per format and framing (0 = TCP, 1 = WS). */
static void send_to_clients(unsigned char *m[NFMT][2], size_t ml[NFMT][2]) {
    ssize_t n = 0;
    for (int c = 0; c <= maxfd; c++) {
        client_t *k = &cl[c];
        if (!k->live || k->pend_len) continue;
        to_fd[n] = c;
        to_buf[n] = (const char *)m[k->fmt][k->ws];
        to_len[n] = ml[k->fmt][k->ws];
        n++;
    }
    ssize_t from = 0;
#ifdef HAVE_URING
    if (use_uring) {
        int broke = 0;
        from = uring_send(to_fd, n, to_buf, to_len, NULL, 0, took, &broke);
        if (broke) {
            fprintf(stderr, "wirelimit-c: io_uring failed; send() from now on\n");
            use_uring = 0;
        }
    }
#endif
    for (ssize_t i = from; i < n; i++) {
        ssize_t w = send(to_fd[i], to_buf[i], to_len[i], MSG_NOSIGNAL);
        took[i] = w < 0 ? -(ssize_t)errno : w;
    }
    for (ssize_t i = 0; i < n; i++) {
        int c = to_fd[i];
        client_t *k = &cl[c];
        const unsigned char *b = (const unsigned char *)to_buf[i];
        size_t len = to_len[i];
        ssize_t w = took[i];
        if (w < 0) {
            if (w != -EAGAIN && w != -EWOULDBLOCK) drop_client(c);
            continue; /* missed this frame (these frames, joined) */
        }
        if ((size_t)w < len) {
            k->pend = malloc(len - (size_t)w);
            memcpy(k->pend, b + w, len - (size_t)w);
            k->pend_len = len - (size_t)w;
            k->pend_off = 0;
            struct epoll_event ce = {.events = EPOLLIN | EPOLLOUT, .data.fd = c};
            epoll_ctl(epfd, EPOLL_CTL_MOD, c, &ce);
        }
    }
}

/* Joined mode: the frames gathered so far, written as one, and the buffers emptied. */
static void flush_joined(unsigned char *m[NFMT][2], size_t ml[NFMT][2], int *joined) {
    send_to_clients(m, ml);
    *joined = 0;
    memset(ml, 0, sizeof(size_t) * NFMT * 2);
}

/* ---- SHA-1 and base64 for the handshake ---- */
static uint32_t rol(uint32_t x, int n) { return (x << n) | (x >> (32 - n)); }
static void sha1(const unsigned char *msg, size_t len, unsigned char out[20]) {
    uint32_t h[5] = {0x67452301, 0xEFCDAB89, 0x98BADCFE, 0x10325476, 0xC3D2E1F0};
    size_t total = ((len + 8) / 64 + 1) * 64;
    unsigned char *m = calloc(total, 1);
    memcpy(m, msg, len);
    m[len] = 0x80;
    uint64_t bits = (uint64_t)len * 8;
    for (int i = 0; i < 8; i++) m[total - 1 - i] = (unsigned char)(bits >> (8 * i));
    for (size_t off = 0; off < total; off += 64) {
        uint32_t w[80];
        for (int i = 0; i < 16; i++)
            w[i] = (uint32_t)m[off + 4 * i] << 24 | (uint32_t)m[off + 4 * i + 1] << 16 |
                   (uint32_t)m[off + 4 * i + 2] << 8 | m[off + 4 * i + 3];
        for (int i = 16; i < 80; i++) w[i] = rol(w[i - 3] ^ w[i - 8] ^ w[i - 14] ^ w[i - 16], 1);
        uint32_t a = h[0], b = h[1], c = h[2], d = h[3], e = h[4];
        for (int i = 0; i < 80; i++) {
            uint32_t f, k;
            if (i < 20) { f = (b & c) | (~b & d); k = 0x5A827999; }
            else if (i < 40) { f = b ^ c ^ d; k = 0x6ED9EBA1; }
            else if (i < 60) { f = (b & c) | (b & d) | (c & d); k = 0x8F1BBCDC; }
            else { f = b ^ c ^ d; k = 0xCA62C1D6; }
            uint32_t t = rol(a, 5) + f + e + k + w[i];
            e = d; d = c; c = rol(b, 30); b = a; a = t;
        }
        h[0] += a; h[1] += b; h[2] += c; h[3] += d; h[4] += e;
    }
    free(m);
    for (int i = 0; i < 5; i++)
        for (int j = 0; j < 4; j++) out[4 * i + j] = (unsigned char)(h[i] >> (24 - 8 * j));
}
static void b64(const unsigned char *in, int len, char *out) {
    static const char t[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    int o = 0;
    for (int i = 0; i < len; i += 3) {
        uint32_t v = (uint32_t)in[i] << 16 | (i + 1 < len ? in[i + 1] << 8 : 0) |
                     (i + 2 < len ? in[i + 2] : 0);
        out[o++] = t[(v >> 18) & 63];
        out[o++] = t[(v >> 12) & 63];
        out[o++] = i + 1 < len ? t[(v >> 6) & 63] : '=';
        out[o++] = i + 2 < len ? t[v & 63] : '=';
    }
    out[o] = 0;
}

/* ---- helpers ---- */
static double now(void) {
    struct timeval tv;
    gettimeofday(&tv, NULL);
    return tv.tv_sec + tv.tv_usec * 1e-6;
}
static void nonblock(int fd) { fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK); }
static int listen_on(int port) {
    int s = socket(AF_INET, SOCK_STREAM, 0), one = 1;
    setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    struct sockaddr_in a = {.sin_family = AF_INET, .sin_port = htons(port)};
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (bind(s, (struct sockaddr *)&a, sizeof a) < 0 || listen(s, 4096) < 0) {
        perror("listen");
        exit(1);
    }
    nonblock(s);
    return s;
}
static char *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) { perror(path); exit(1); }
    fseek(f, 0, SEEK_END);
    *len = (size_t)ftell(f);
    fseek(f, 0, SEEK_SET);
    char *b = malloc(*len);
    if (fread(b, 1, *len, f) != *len) { perror("fread"); exit(1); }
    fclose(f);
    return b;
}
static size_t ws_header(unsigned char *h, size_t len, int opcode) {
    h[0] = (unsigned char)(0x80 | opcode);
    if (len < 126) { h[1] = (unsigned char)len; return 2; }
    if (len < 65536) { h[1] = 126; h[2] = (unsigned char)(len >> 8); h[3] = (unsigned char)len; return 4; }
    h[1] = 127;
    for (int i = 0; i < 8; i++) h[2 + i] = (unsigned char)(len >> (56 - 8 * i));
    return 10;
}
static int parse_fmt(const char *s) {
    const char *p = strstr(s, "format=");
    if (!p) return F_JSON;
    p += 7;
    if (!strncmp(p, "msgpack", 7)) return F_MSGPACK;
    if (!strncmp(p, "binary", 6)) return F_BINARY;
    return F_JSON;
}
static void drop_client(int fd) {
    epoll_ctl(epfd, EPOLL_CTL_DEL, fd, NULL);
    close(fd);
    free(cl[fd].pend);
    memset(&cl[fd], 0, sizeof cl[fd]);
}
static void send_all_blocking_ish(int fd, const char *b, size_t n) {
    /* handshake replies are small: the socket buffer takes them whole */
    if (send(fd, b, n, MSG_NOSIGNAL) != (ssize_t)n) drop_client(fd);
}

static void handshake(int fd) {
    client_t *c = &cl[fd];
    if (c->ws) {
        char *end = strstr(c->in, "\r\n\r\n");
        if (!end) return;
        c->fmt = parse_fmt(c->in);
        char *k = strcasestr(c->in, "Sec-WebSocket-Key:");
        if (!k) { drop_client(fd); return; }
        k += 18;
        while (*k == ' ') k++;
        char key[128];
        int n = 0;
        while (k[n] && k[n] != '\r' && n < 60) { key[n] = k[n]; n++; }
        memcpy(key + n, "258EAFA5-E914-47DA-95CA-C5AB0DC85B11", 36);
        unsigned char dig[20];
        sha1((unsigned char *)key, (size_t)n + 36, dig);
        char acc[32];
        b64(dig, 20, acc);
        char resp[512];
        int rl = snprintf(resp, sizeof resp,
                          "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                          "Connection: Upgrade\r\nSec-WebSocket-Accept: %s\r\n\r\n", acc);
        size_t hl = strlen(HELLO);
        unsigned char h[10];
        size_t hh = ws_header(h, hl, 1);
        memcpy(resp + rl, h, hh);
        memcpy(resp + rl + hh, HELLO, hl);
        send_all_blocking_ish(fd, resp, rl + hh + hl);
    } else {
        char *end = strchr(c->in, '\n');
        if (!end) return;
        c->fmt = parse_fmt(c->in);
        char resp[256];
        int rl = snprintf(resp, sizeof resp, "%s\n", HELLO);
        send_all_blocking_ish(fd, resp, (size_t)rl);
    }
    if (cl[fd].used) cl[fd].live = 1;
}

int main(int argc, char **argv) {
    if (argc != 11) {
        fprintf(stderr, "usage: %s FEEDER_PORT WS_PORT TCP_PORT TCP_FORMAT "
                        "JSON_TPL T_OFF SEQ_OFF MSGPACK_TPL T_OFF SEQ_OFF\n", argv[0]);
        return 2;
    }
    struct rlimit rl;
    getrlimit(RLIMIT_NOFILE, &rl);
    rl.rlim_cur = rl.rlim_max;
    setrlimit(RLIMIT_NOFILE, &rl);
    int feeder_port = atoi(argv[1]), ws_port = atoi(argv[2]), tcp_port = atoi(argv[3]);
    const char *tcp_fmt = argv[4];
    size_t tlen[NFMT];
    char *tpl[NFMT];
    size_t toff[NFMT], soff[NFMT];
    tpl[F_JSON] = read_file(argv[5], &tlen[F_JSON]);
    toff[F_JSON] = (size_t)atol(argv[6]);
    soff[F_JSON] = (size_t)atol(argv[7]);
    tpl[F_MSGPACK] = read_file(argv[8], &tlen[F_MSGPACK]);
    toff[F_MSGPACK] = (size_t)atol(argv[9]);
    soff[F_MSGPACK] = (size_t)atol(argv[10]);
    uint32_t seq = 0;
    tlen[F_BINARY] = FRAME_BYTES;
    tpl[F_BINARY] = malloc(FRAME_BYTES);
    cl = calloc(MAXFD, sizeof *cl);
    epfd = epoll_create1(0);

    int fs = socket(AF_INET, SOCK_STREAM, 0);
    struct sockaddr_in fa = {.sin_family = AF_INET, .sin_port = htons(feeder_port)};
    fa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (connect(fs, (struct sockaddr *)&fa, sizeof fa) < 0) { perror("feeder"); return 1; }
    nonblock(fs);
    struct epoll_event ev = {.events = EPOLLIN, .data.fd = fs};
    epoll_ctl(epfd, EPOLL_CTL_ADD, fs, &ev);
    int lws = -1, ltcp = -1;
    if (ws_port) {
        lws = listen_on(ws_port);
        ev.data.fd = lws;
        epoll_ctl(epfd, EPOLL_CTL_ADD, lws, &ev);
        printf("websocket ws://127.0.0.1:%d/stream\n", ws_port);
    }
    if (tcp_port) {
        ltcp = listen_on(tcp_port);
        ev.data.fd = ltcp;
        epoll_ctl(epfd, EPOLL_CTL_ADD, ltcp, &ev);
        printf("tcp tcp://127.0.0.1:%d\n", tcp_port);
    }
    fflush(stdout);

    unsigned char frame[FRAME_BYTES];
    size_t flen = 0;
    /* per format and framing (0 = TCP, 1 = WebSocket): the message of the current frame */
    unsigned char *msg[NFMT][2];
    size_t mlen[NFMT][2];
    for (int f = 0; f < NFMT; f++)
        for (int w = 0; w < 2; w++) msg[f][w] = malloc(tlen[f] + 16);
    const char *uring_env = getenv("WIRELIMIT_URING");
    if (uring_env != NULL && strcmp(uring_env, "1") == 0) {
#ifdef HAVE_URING
        int err = uring_open();
        if (err) {
            fprintf(stderr, "wirelimit-c: no io_uring here: %s\n", strerror(err));
            return 2;
        }
        use_uring = 1;
#else
        fprintf(stderr, "wirelimit-c: built without io_uring\n");
        return 2;
#endif
    }
    const char *join_env = getenv("WIRELIMIT_JOIN");
    int join = join_env != NULL && strcmp(join_env, "1") == 0;
    /* joined mode: the messages of the frames read so far, back to back */
    unsigned char *jmsg[NFMT][2];
    size_t jlen[NFMT][2];
    int joined = 0;
    for (int f = 0; f < NFMT; f++)
        for (int w = 0; w < 2; w++) {
            jmsg[f][w] = join ? malloc(JOIN_MAX * (tlen[f] + 16)) : NULL;
            jlen[f][w] = 0;
        }
    struct epoll_event evs[512];
    for (;;) {
        int n = epoll_wait(epfd, evs, 512, -1);
        for (int i = 0; i < n; i++) {
            int fd = evs[i].data.fd;
            if (fd == lws || fd == ltcp) {
                for (;;) {
                    int c = accept(fd, NULL, NULL);
                    if (c < 0) break;
                    if (c >= MAXFD) { close(c); continue; }
                    nonblock(c);
                    int one = 1;
                    setsockopt(c, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
                    memset(&cl[c], 0, sizeof cl[c]);
                    cl[c].used = 1;
                    cl[c].ws = fd == lws;
                    if (c > maxfd) maxfd = c;
                    struct epoll_event ce = {.events = EPOLLIN, .data.fd = c};
                    epoll_ctl(epfd, EPOLL_CTL_ADD, c, &ce);
                    if (fd == ltcp && strcmp(tcp_fmt, "-") != 0) {
                        char q[64];
                        snprintf(q, sizeof q, "format=%s", tcp_fmt);
                        cl[c].fmt = parse_fmt(q);
                        cl[c].live = 1;
                    }
                }
            } else if (fd == fs) {
                for (;;) {
                    ssize_t r = recv(fs, frame + flen, FRAME_BYTES - flen, 0);
                    if (r == 0) return 0;
                    if (r < 0) break;
                    flen += (size_t)r;
                    if (flen < FRAME_BYTES) continue;
                    flen = 0;
                    double t = now();
                    memcpy(tpl[F_BINARY], frame, FRAME_BYTES);
                    char stamp[32];
                    snprintf(stamp, sizeof stamp, "%.6f", t);
                    memcpy(tpl[F_JSON] + toff[F_JSON], stamp, 17);
                    seq++;
                    char sq[16];
                    snprintf(sq, sizeof sq, "%07u", 1000000u + seq % 9000000u);
                    memcpy(tpl[F_JSON] + soff[F_JSON], sq, 7);
                    for (int b = 0; b < 4; b++)
                        tpl[F_MSGPACK][soff[F_MSGPACK] + b] = (char)(seq >> (24 - 8 * b));
                    uint64_t bitsd;
                    memcpy(&bitsd, &t, 8);
                    for (int b = 0; b < 8; b++)
                        tpl[F_MSGPACK][toff[F_MSGPACK] + b] = (char)(bitsd >> (56 - 8 * b));
                    for (int f = 0; f < NFMT; f++) {
                        size_t hl = ws_header(msg[f][1], tlen[f], f == F_JSON ? 1 : 2);
                        memcpy(msg[f][1] + hl, tpl[f], tlen[f]);
                        mlen[f][1] = hl + tlen[f];
                        memcpy(msg[f][0], tpl[f], tlen[f]);
                        mlen[f][0] = tlen[f];
                        if (f == F_JSON) msg[f][0][mlen[f][0]++] = '\n';
                    }
                    if (!join) {
                        send_to_clients(msg, mlen);
                        continue;
                    }
                    for (int f = 0; f < NFMT; f++)
                        for (int w = 0; w < 2; w++) {
                            memcpy(jmsg[f][w] + jlen[f][w], msg[f][w], mlen[f][w]);
                            jlen[f][w] += mlen[f][w];
                        }
                    if (++joined == JOIN_MAX) flush_joined(jmsg, jlen, &joined);
                }
                if (joined) flush_joined(jmsg, jlen, &joined); /* the read is done */
            } else {
                client_t *k = &cl[fd];
                if (!k->used) continue;
                if (evs[i].events & EPOLLOUT && k->pend_len) {
                    ssize_t w = send(fd, k->pend + k->pend_off, k->pend_len, MSG_NOSIGNAL);
                    if (w > 0) {
                        k->pend_off += (size_t)w;
                        k->pend_len -= (size_t)w;
                    } else if (w < 0 && errno != EAGAIN) {
                        drop_client(fd);
                        continue;
                    }
                    if (!k->pend_len) {
                        free(k->pend);
                        k->pend = NULL;
                        struct epoll_event ce = {.events = EPOLLIN, .data.fd = fd};
                        epoll_ctl(epfd, EPOLL_CTL_MOD, fd, &ce);
                    }
                }
                if (evs[i].events & (EPOLLIN | EPOLLHUP | EPOLLERR)) {
                    char tmp[4096];
                    char *dst = k->live ? tmp : k->in + k->inlen;
                    size_t room = k->live ? sizeof tmp : sizeof k->in - 1 - (size_t)k->inlen;
                    if (room == 0) { drop_client(fd); continue; }
                    ssize_t r = recv(fd, dst, room, 0);
                    if (r == 0 || (r < 0 && errno != EAGAIN)) { drop_client(fd); continue; }
                    if (r > 0 && !k->live) {
                        k->inlen += (int)r;
                        k->in[k->inlen] = 0;
                        handshake(fd);
                    }
                }
            }
        }
    }
}
