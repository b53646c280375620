% Run the MSS reference filter ins_mekf_psi.m (MSS as of August 2022) on inputs.csv and
% write reference.csv: the INS state (16) and diag(P_prd) (15) after every step.
% Usage: octave --no-gui --quiet run_mss.m /path/to/MSS/GNC
args = argv();
addpath(args{1});
D = dlmread('inputs.csv', ',', 1, 0);
n = size(D, 1);
mu = 63.4396 * pi / 180;
x_ins = [0; 0; 0;  0.5; 0.2; 0;  0; 0; 0;  cos(1.25); 0; 0; sin(1.25);  0; 0; 0];
P_prd = diag([1.6e-5*ones(1,3) 1.6e-5*ones(1,3) 3e-6*ones(1,3) 5e-8*ones(1,3) 2.5e-7*ones(1,3)]);
P_prd = P_prd * 1e3;
Qd = diag([1.333e-4*ones(1,3) 8.32e-6*ones(1,3) 2.618e-5*ones(1,3) 6.55e-7*ones(1,3)]);
Rd = diag([1e-3*ones(1,3) 1e-4*ones(1,3) 1e-3*ones(1,3) 1e-4]);
out = zeros(n, 31);
for i = 1:n
  h = D(i, 2); f = D(i, 3:5)'; w = D(i, 6:8)';
  if D(i, 9) == 1
    [x_ins, P_prd] = ins_mekf_psi(x_ins, P_prd, mu, h, Qd, Rd, f, w, D(i, 16), D(i, 10:12)', D(i, 13:15)');
  else
    [x_ins, P_prd] = ins_mekf_psi(x_ins, P_prd, mu, h, Qd, Rd, f, w, D(i, 16));
  end
  out(i, :) = [x_ins' diag(P_prd)'];
end
fid = fopen('reference.csv', 'w');
fprintf(fid, 'pn,pe,pd,vn,ve,vd,bax,bay,baz,qw,qx,qy,qz,bgx,bgy,bgz');
for j = 1:15, fprintf(fid, ',P%d', j); end
fprintf(fid, '\n');
fclose(fid);
dlmwrite('reference.csv', out, '-append', 'delimiter', ',', 'precision', 17);
