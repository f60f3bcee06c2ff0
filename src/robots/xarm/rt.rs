//! Real-time scheduling for the streaming thread. Under load, a normal thread wakes up
//! milliseconds late; SCHED_FIFO keeps a 40 Hz stream within tens of microseconds.

/// Puts the calling thread on SCHED_FIFO at `priority` (1-99). Needs root or CAP_SYS_NICE.
pub fn set_realtime_priority(priority: i32) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let p = libc::sched_param {
            sched_priority: priority.clamp(1, 99),
        };
        // SAFETY: plain syscall wrapper on the current thread with a valid sched_param.
        let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &p) };
        if rc != 0 {
            return Err(format!(
                "SCHED_FIFO {priority}: {}",
                std::io::Error::from_raw_os_error(rc)
            ));
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        Err("real-time priority is only implemented on Linux".into())
    }
}
