/* relay/_uring.h: non-blocking sends to many sockets, passed to the kernel as io_uring
 * batches. Shared by relay/_fanout.c (the hub's C fan-out) and benchmarks/wirelimit.c
 * (the wire limit's io_uring mode, information), so both measure the same code.
 *
 * One io_uring_enter() submits up to RING_ENTRIES IORING_OP_SEND entries, each with
 * MSG_DONTWAIT (a full socket completes at once with -EAGAIN instead of waiting for room)
 * and MSG_NOSIGNAL, and their results are read from the completion ring: one system call
 * per batch instead of one per socket. A send that did not complete inline (a kernel that
 * parks it despite MSG_DONTWAIT) is cancelled and reported as what it took.
 *
 * Linux 5.6+ (IORING_OP_SEND); HAVE_URING is defined where the headers have it. One ring
 * per process, not thread-safe (the caller serialises); a forked child opens its own.
 *
 * uring_open() -> 0 or the errno that says why there is no ring.
 * uring_send(fds, n, bufs, lens, buf, len, sent, broke) -> how many of fds[0..n) have
 *     their result in sent (bytes taken, or -errno); the caller sends the others itself.
 *     bufs/lens: each socket's bytes, or NULL to send buf/len to every one. *broke is set
 *     (and the ring closed) when it is not to be used again.
 */
#ifndef RELAY_URING_H
#define RELAY_URING_H

#include <errno.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <unistd.h>

#ifndef MSG_NOSIGNAL
#define MSG_NOSIGNAL 0
#endif

#define SEND_FLAGS (MSG_DONTWAIT | MSG_NOSIGNAL)

#if defined(__linux__) && defined(__has_include)
#if __has_include(<linux/io_uring.h>) && __has_include(<linux/version.h>)
#include <linux/version.h>
#if LINUX_VERSION_CODE >= KERNEL_VERSION(5, 6, 0)
#define HAVE_URING 1
#endif
#endif
#endif

#ifdef HAVE_URING
#include <limits.h>
#include <linux/io_uring.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <sys/syscall.h>

#define URING_PENDING ((ssize_t)(-SSIZE_MAX - 1)) /* no result yet */

#define RING_ENTRIES 256u
#define CANCEL_TAG ((__u64)1 << 63)

typedef struct {
    int fd;
    pid_t pid;
    unsigned entries;
    unsigned *sq_tail, *sq_mask, *sq_array;
    unsigned *cq_head, *cq_tail, *cq_mask;
    struct io_uring_sqe *sqes;
    struct io_uring_cqe *cqes;
    void *sq_map, *cq_map;
    size_t sq_len, cq_len, sqes_len;
} ring_t;

static ring_t ring = {.fd = -1};

static void
ring_close(void)
{
    if (ring.fd < 0) {
        return;
    }
    /* in a forked child these are the child's own mappings and descriptor: the
       parent's ring lives on */
    if (ring.sqes != NULL) {
        munmap(ring.sqes, ring.sqes_len);
    }
    if (ring.cq_map != NULL && ring.cq_map != ring.sq_map) {
        munmap(ring.cq_map, ring.cq_len);
    }
    if (ring.sq_map != NULL) {
        munmap(ring.sq_map, ring.sq_len);
    }
    close(ring.fd);
    memset(&ring, 0, sizeof ring);
    ring.fd = -1;
}

static int
ring_supports(int fd)
{
    size_t size = sizeof(struct io_uring_probe) + 256 * sizeof(struct io_uring_probe_op);
    struct io_uring_probe *probe = calloc(1, size);
    if (probe == NULL) {
        return ENOMEM;
    }
    int err = 0;
    if (syscall(__NR_io_uring_register, fd, IORING_REGISTER_PROBE, probe, 256) < 0) {
        err = errno;
    }
    else if (probe->last_op < IORING_OP_SEND ||
             !(probe->ops[IORING_OP_SEND].flags & IO_URING_OP_SUPPORTED) ||
             !(probe->ops[IORING_OP_ASYNC_CANCEL].flags & IO_URING_OP_SUPPORTED)) {
        err = EOPNOTSUPP;
    }
    free(probe);
    return err;
}

/* 0, or the errno that says why there is no ring */
static int
uring_open(void)
{
    if (ring.fd >= 0 && ring.pid == getpid()) {
        return 0;
    }
    ring_close(); /* a forked child's copy of its parent's ring */
    struct io_uring_params p;
    memset(&p, 0, sizeof p);
    int fd = (int)syscall(__NR_io_uring_setup, RING_ENTRIES, &p);
    if (fd < 0) {
        return errno;
    }
    int err = ring_supports(fd);
    if (err) {
        close(fd);
        return err;
    }
    ring.fd = fd;
    ring.pid = getpid();
    ring.entries = p.sq_entries < p.cq_entries / 2 ? p.sq_entries : p.cq_entries / 2;
    ring.sq_len = p.sq_off.array + p.sq_entries * sizeof(unsigned);
    ring.cq_len = p.cq_off.cqes + p.cq_entries * sizeof(struct io_uring_cqe);
    int single = (p.features & IORING_FEAT_SINGLE_MMAP) != 0;
    if (single && ring.cq_len > ring.sq_len) {
        ring.sq_len = ring.cq_len;
    }
    ring.sq_map = mmap(NULL, ring.sq_len, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_POPULATE,
                       fd, IORING_OFF_SQ_RING);
    if (ring.sq_map == MAP_FAILED) {
        ring.sq_map = NULL;
        goto fail;
    }
    if (single) {
        ring.cq_map = ring.sq_map;
    }
    else {
        ring.cq_map = mmap(NULL, ring.cq_len, PROT_READ | PROT_WRITE,
                           MAP_SHARED | MAP_POPULATE, fd, IORING_OFF_CQ_RING);
        if (ring.cq_map == MAP_FAILED) {
            ring.cq_map = NULL;
            goto fail;
        }
    }
    ring.sqes_len = p.sq_entries * sizeof(struct io_uring_sqe);
    ring.sqes = mmap(NULL, ring.sqes_len, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_POPULATE,
                     fd, IORING_OFF_SQES);
    if (ring.sqes == MAP_FAILED) {
        ring.sqes = NULL;
        goto fail;
    }
    char *sq = ring.sq_map, *cq = ring.cq_map;
    ring.sq_tail = (unsigned *)(sq + p.sq_off.tail);
    ring.sq_mask = (unsigned *)(sq + p.sq_off.ring_mask);
    ring.sq_array = (unsigned *)(sq + p.sq_off.array);
    ring.cq_head = (unsigned *)(cq + p.cq_off.head);
    ring.cq_tail = (unsigned *)(cq + p.cq_off.tail);
    ring.cq_mask = (unsigned *)(cq + p.cq_off.ring_mask);
    ring.cqes = (struct io_uring_cqe *)(cq + p.cq_off.cqes);
    return 0;
fail:
    err = errno;
    ring_close();
    return err;
}

static int
ring_enter(unsigned submit, unsigned wait)
{
    int r;
    do {
        r = (int)syscall(__NR_io_uring_enter, ring.fd, submit, wait,
                         wait ? IORING_ENTER_GETEVENTS : 0, NULL, 0);
    } while (r < 0 && errno == EINTR);
    return r;
}

/* Take the completions there are; the number of sends among them. */
static unsigned
ring_reap(const ssize_t base, ssize_t *sent, unsigned *cancels)
{
    unsigned head = *ring.cq_head;
    unsigned tail = __atomic_load_n(ring.cq_tail, __ATOMIC_ACQUIRE);
    unsigned sends = 0;
    for (; head != tail; head++) {
        const struct io_uring_cqe *cqe = &ring.cqes[head & *ring.cq_mask];
        if (cqe->user_data & CANCEL_TAG) {
            (*cancels)++;
            continue;
        }
        int res = cqe->res;
        /* a cancelled send took nothing */
        sent[base + (ssize_t)cqe->user_data] = res == -ECANCELED ? 0 : res;
        sends++;
    }
    __atomic_store_n(ring.cq_head, head, __ATOMIC_RELEASE);
    return sends;
}

static void
ring_prep(struct io_uring_sqe *sqe, __u8 opcode, __u64 user_data)
{
    memset(sqe, 0, sizeof *sqe);
    sqe->opcode = opcode;
    sqe->user_data = user_data;
}

/* One batch (count <= ring.entries) from fds[base]; how many of them have their result in
   sent (the others were never submitted: their turn is the caller's send()). 1 in *broke
   when the ring is not to be used again. */
static unsigned
ring_batch(const int *fds, ssize_t base, unsigned count, const char *const *bufs,
           const size_t *lens, const char *buf, size_t len, ssize_t *sent, int *broke)
{
    unsigned tail = *ring.sq_tail;
    unsigned mask = *ring.sq_mask;
    for (unsigned i = 0; i < count; i++) {
        unsigned idx = (tail + i) & mask;
        struct io_uring_sqe *sqe = &ring.sqes[idx];
        ring_prep(sqe, IORING_OP_SEND, i);
        sqe->fd = fds[base + i];
        sqe->addr = (__u64)(uintptr_t)(bufs ? bufs[base + i] : buf);
        sqe->len = (__u32)(lens ? lens[base + i] : len);
        sqe->msg_flags = SEND_FLAGS;
        ring.sq_array[idx] = idx;
    }
    __atomic_store_n(ring.sq_tail, tail + count, __ATOMIC_RELEASE);
    /* the kernel consumes entries in order: the first `submitted` are in flight */
    unsigned submitted = 0;
    while (submitted < count) {
        int r = ring_enter(count - submitted, 0);
        if (r <= 0) {
            /* the rest stay unsubmitted: the ring is closed below, before any other
               io_uring_enter() could pass them to the kernel */
            *broke = 1;
            break;
        }
        submitted += (unsigned)r;
    }
    unsigned cancels = 0, done = ring_reap(base, sent, &cancels);
    if (done == submitted || *broke) {
        /* broke: the ring is closed next, which cancels whatever still waits; what did
           not answer is reported as not taken */
        return submitted;
    }
    /* Sends still waiting for room (a kernel that does not honour MSG_DONTWAIT here):
       cancel each. One that completed meanwhile answers the cancel with -ENOENT or
       -EALREADY, and its own completion comes anyway. The kernel has consumed every
       entry before these, so they are the next it reads. */
    unsigned want = 0;
    tail = *ring.sq_tail;
    for (unsigned i = 0; i < submitted; i++) {
        if (sent[base + i] != URING_PENDING) {
            continue;
        }
        unsigned idx = (tail + want) & mask;
        struct io_uring_sqe *sqe = &ring.sqes[idx];
        ring_prep(sqe, IORING_OP_ASYNC_CANCEL, CANCEL_TAG | i);
        sqe->fd = -1;
        sqe->addr = i; /* the user_data of the send to cancel */
        ring.sq_array[idx] = idx;
        want++;
    }
    __atomic_store_n(ring.sq_tail, tail + want, __ATOMIC_RELEASE);
    unsigned posted = 0;
    while (posted < want) {
        int r = ring_enter(want - posted, 0);
        if (r <= 0) {
            *broke = 1;
            return submitted;
        }
        posted += (unsigned)r;
    }
    while (done < submitted || cancels < posted) {
        if (ring_enter(0, 1) < 0) {
            *broke = 1;
            break;
        }
        done += ring_reap(base, sent, &cancels);
    }
    return submitted;
}

static ssize_t
uring_send(const int *fds, ssize_t n, const char *const *bufs, const size_t *lens,
           const char *buf, size_t len, ssize_t *sent, int *broke)
{
    ssize_t handled = 0;
    *broke = 0;
    if (uring_open() != 0) {
        *broke = 1;
        return 0;
    }
    for (ssize_t i = 0; i < n; i++) {
        sent[i] = URING_PENDING;
    }
    while (handled < n) {
        ssize_t left = n - handled;
        unsigned count = left < (ssize_t)ring.entries ? (unsigned)left : ring.entries;
        unsigned submitted =
            ring_batch(fds, handled, count, bufs, lens, buf, len, sent, broke);
        for (unsigned i = 0; i < submitted; i++) {
            if (sent[handled + i] == URING_PENDING) {
                sent[handled + i] = 0; /* no answer: report that it took nothing */
            }
        }
        handled += submitted;
        if (*broke) {
            ring_close();
            break;
        }
    }
    return handled;
}
#endif /* HAVE_URING */

#endif /* RELAY_URING_H */
