#!/usr/bin/env python3
# The CPU the live view adds (#28): `kinectd capture` under fakenect, without
# a viewer and with headless Chromium (started once, through chromedriver,
# as a user's open browser) on `--view`, interleaved N times. Prints each
# run (kinectd's own CPU from wait4, the browser's from /proc, drops,
# frames the page counted) and the median ratio.
#
#   cargo build --release
#   cargo run --release --example to_fakenect -- ../shared/data/7scenes-redkitchen-150-199 /tmp/k7
#   python3 benches/live_view_cpu.py /tmp/k7 3
#
# Needs chromium and chromium-driver (as .ci/run installs) and
# libfreenect-bin's fakenect library.
import os, subprocess, sys, time, json, shutil, tempfile, re, socket, http.client, signal
BIN=os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'target', 'release', 'kinectd')
REC=sys.argv[1]; N=int(sys.argv[2])
env=dict(os.environ, FAKENECT_PATH=REC, LD_LIBRARY_PATH='/usr/lib/x86_64-linux-gnu/fakenect/', KINECTD_LOG='warn')
work=tempfile.mkdtemp(prefix='kinectd-view-cpu-')
cfg=os.path.join(work, 'kinectd.toml')
open(cfg,'w').write('[acquisition]\ntarget_fps = 30.0\n')
s=socket.socket(); s.bind(('127.0.0.1',0)); port=s.getsockname()[1]; s.close()
drv=subprocess.Popen(['chromedriver',f'--port={port}'],stdout=subprocess.PIPE,stderr=subprocess.DEVNULL,text=True,start_new_session=True)
while 'started successfully' not in drv.stdout.readline(): pass
def wd(method,path,body=None):
    c=http.client.HTTPConnection('127.0.0.1',port,timeout=120)
    c.request(method,path,body=json.dumps(body) if body is not None else None,headers={'Content-Type':'application/json'})
    return json.loads(c.getresponse().read())['value']
prof=tempfile.mkdtemp(dir=work)
args=['--headless=new','--no-sandbox','--use-angle=swiftshader','--enable-unsafe-swiftshader','--disable-dev-shm-usage','--no-first-run','--disable-background-networking','--window-size=1280,800','--user-data-dir='+prof]
sid=wd('POST','/session',{'capabilities':{'alwaysMatch':{'browserName':'chrome','goog:chromeOptions':{'binary':'/usr/bin/chromium','args':args}}}})['sessionId']
def tree_cpu(root):
    # utime+stime of every process in root's session (chromedriver and chromium)
    hz=os.sysconf('SC_CLK_TCK'); total=0
    sid_=os.getsid(root)
    for pid in os.listdir('/proc'):
        if not pid.isdigit(): continue
        try:
            if os.getsid(int(pid))!=sid_: continue
            f=open(f'/proc/{pid}/stat').read().rsplit(')',1)[1].split()
            total+=int(f[11])+int(f[12])
        except Exception: pass
    return total/hz
time.sleep(2)
def run(view):
    out=tempfile.mkdtemp(prefix='cap',dir=work); shutil.rmtree(out)
    a=[BIN,'capture','--out',out,'--config',cfg,'--calibration',REC+'/calibration.toml']
    if view: a+=['--view','127.0.0.1:0']
    c0=tree_cpu(drv.pid); t0=time.time()
    p=subprocess.Popen(a,env=env,stdout=subprocess.PIPE,stderr=subprocess.DEVNULL,text=True)
    if view:
        url=re.search(r'http://\S+',p.stdout.readline()).group(0)
        wd('POST',f'/session/{sid}/url',{'url':url})
    p.stdout.read()
    _,status,ru=os.wait4(p.pid,0)
    wall=time.time()-t0
    frames_seen=None
    if view:
        frames_seen=wd('POST',f'/session/{sid}/execute/sync',{'script':'return window.kinectdView.frames','args':[]})
        wd('POST',f'/session/{sid}/url',{'url':'about:blank'})
    browser=tree_cpu(drv.pid)-c0
    r=json.load(open(out+'/report.json')); t=r['totals']
    res=dict(view=view, cpu=round(ru.ru_utime+ru.ru_stime,3), browser_cpu=round(browser,2), wall=round(wall,2), frames=t['frames'], frames_in=t['frames_in'], drops=t['drops']['registration_queue'], caught_up=t['caught_up'], page_frames=frames_seen, rss_mb=round(ru.ru_maxrss/1024))
    shutil.rmtree(out)
    time.sleep(1)
    return res
rows=[]
for i in range(N):
    for v in (False,True):
        r=run(v); rows.append(r); print(json.dumps(r),flush=True)
import statistics as st
a=[r['cpu'] for r in rows if not r['view']]; b=[r['cpu'] for r in rows if r['view']]
print('kinectd CPU without a viewer: median %.2f s; with: median %.2f s; ratio %.3f' % (st.median(a), st.median(b), st.median(b)/st.median(a)))
print('pairwise ratios', [round(y/x,3) for x,y in zip(a,b)])
print('drops', [(r['view'],r['drops']) for r in rows])
wd('DELETE',f'/session/{sid}')
os.killpg(drv.pid, signal.SIGTERM)
